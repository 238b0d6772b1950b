"""Sphinx configuration of the safeguard-core documentation site.

Build it with ``python3 dev.py docs`` (or, with the venv's tools, ``sphinx-build -E -W --keep-going -b html docs
docs/_build/html``). Warnings are errors. The build needs no network: no intersphinx, and math is rendered by
MathJax in the reader's browser from the copy the build puts in ``_static`` (sphinx-mathjax-offline), so the
pages read offline too.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
# The framework, the reference plugins and the contrib distributions, importable from this checkout even without
# the editable install (autodoc imports them; none of them does expensive work at import time).
for path in [ROOT, ROOT / "plugins", *sorted((ROOT / "contrib").glob("*/src")), DOCS / "sphinxext"]:
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

project = "safeguard-core"
author = "safeguard-core contributors"
copyright = "safeguard-core contributors"
release = version = "0.1.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # MathJax from the package (PyPI), copied into _static: equations render offline
    "sphinx_gallery.gen_gallery",
    "safeguard_docs",  # sphinxext/safeguard_docs.py: example time limit, figure check, links of included files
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

# API reference: docstrings in source order. They are reST prose (no napoleon: it would read the first line of an
# attribute's ``#:`` comment, "Name: text", as "type: description").
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
# Every cross-reference must resolve (a renamed function breaks the build), except names of other libraries (no
# intersphinx: the build is offline) and private names (not in the reference), which render as plain text.
nitpicky = True
EXTERNAL = r"(numpy|np|abc|pathlib|os|collections|typing|types|enum|io|inspect|dataclasses|concurrent|hypothesis|click"
EXTERNAL += r"|matplotlib|torch|pluggy|gymnasium|scipy|numba|fcl)(\..+)?"
nitpick_ignore_regex = [(r"py:.*", EXTERNAL), (r"py:.*", r"(.+\.)?_\w+")]

html_theme = "furo"
html_title = "safeguard-core"
html_static_path: list[str] = []

# The example gallery (sphinx-gallery): examples/plot_*.py run at build time, output in docs/auto_examples/.
# A failing example fails the build; so does one over its time limit or without a figure (sphinxext/safeguard_docs.py).
sphinx_gallery_conf = {
    "examples_dirs": ["../examples"],
    "gallery_dirs": ["auto_examples"],
    "filename_pattern": "/plot_",
    "ignore_pattern": r"__init__\.py|safeguard_toy3d_plugin\.py",  # a module the plugin example imports, not a page
    "abort_on_example_error": True,
    # Run every example on every build, also those whose source did not change since the last build (by default
    # sphinx-gallery reuses their old output): an example broken by a change elsewhere must fail the build.
    "run_stale_examples": True,
    "download_all_examples": False,
    "remove_config_comments": True,
    "reset_modules": ("matplotlib", "safeguard_docs.example_time_limit"),
    "reset_modules_order": "both",
}
