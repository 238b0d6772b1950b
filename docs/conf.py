"""Sphinx configuration of the safeguard-core documentation site.

Build it with ``python3 dev.py docs`` (or, with the venv's tools, ``sphinx-build -W --keep-going -b html docs
docs/_build/html``). Warnings are errors. The build needs no network: no intersphinx, and math is rendered by
MathJax in the reader's browser.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
# The framework, the reference plugins and the contrib distributions, importable from this checkout even without
# the editable install (autodoc imports them; none of them does expensive work at import time).
for path in [ROOT, ROOT / "plugins", *sorted((ROOT / "contrib").glob("*/src"))]:
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

project = "safeguard-core"
author = "safeguard-core contributors"
copyright = "safeguard-core contributors"
release = version = "0.1.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "sphinx.ext.mathjax",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# figures/: data and images the pages show (figures/README.md says how to regenerate them), not pages.
exclude_patterns = ["_build", "figures", "**/.ipynb_checkpoints"]
templates_path: list[str] = []

# Markdown (MyST): $...$ / $$...$$ math and \begin{...} environments, anchors for section links.
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3
myst_dmath_double_inline = True

# API reference: docstrings in source order, numpy/Google style sections through napoleon.
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
napoleon_google_docstring = True
napoleon_numpy_docstring = True

html_theme = "furo"
html_title = "safeguard-core"
html_static_path: list[str] = []

# The example gallery (sphinx-gallery): examples/plot_*.py run at build time, output in docs/auto_examples/.
# A failing example fails the build. Without examples/README.rst (a checkout without the gallery) the gallery
# is left out, and so is its entry in the table of contents.
HAVE_GALLERY = (ROOT / "examples" / "README.rst").is_file()
abort_on_example_error = True
if HAVE_GALLERY:
    extensions.append("sphinx_gallery.gen_gallery")
    sphinx_gallery_conf = {
        "examples_dirs": ["../examples"],
        "gallery_dirs": ["auto_examples"],
        "filename_pattern": "/plot_",
        "abort_on_example_error": True,
        "download_all_examples": False,
        "remove_config_comments": True,
    }
else:
    exclude_patterns.append("auto_examples")

GALLERY_ENTRY = "auto_examples/index"


def _drop_gallery_entry(app, docname, source):
    """Without the gallery, remove its line from the index's table of contents (else: a missing-document
    warning, which is an error here)."""
    if docname == "index" and not HAVE_GALLERY:
        source[0] = "\n".join(line for line in source[0].splitlines() if line.strip() != GALLERY_ENTRY)


_LINK = re.compile(r"\]\((?![a-z]+:|#|/)([^)\s#]+\.md)(#[^)\s]*)?\)")


def _site_links(app, relative_path, parent_docname, content):
    """Links in Markdown files included from outside docs/ (the contrib READMEs) are relative to where those
    files live, for a reader on the repository. On the site, point them at the pages that show the same text:
    a guide under docs/ at its page, the repository's README at the index; anything else stays as it is."""
    here = (DOCS / relative_path).resolve().parent

    def page(match):
        target = (here / match.group(1)).resolve()
        anchor = match.group(2) or ""
        if target == ROOT / "README.md":
            return f"](/index.md{anchor})"
        if target.is_relative_to(DOCS):
            return f"](/{target.relative_to(DOCS).as_posix()}{anchor})"
        return match.group(0)

    content[0] = _LINK.sub(page, content[0])


def setup(app):
    app.connect("source-read", _drop_gallery_entry)
    app.connect("include-read", _site_links)
