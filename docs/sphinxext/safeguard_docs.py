"""The site's own Sphinx extension (docs/conf.py loads it): a time limit for each gallery example, a check that the
built pages show their figures and typeset their equations offline, and site links in the Markdown files included
from outside docs/.

It is a module, not code in conf.py, so that sphinx-gallery can name ``example_time_limit`` by its qualified name
(a function object in the configuration cannot be pickled: a warning, and warnings are errors here).
"""

from __future__ import annotations

import re
import signal
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1]
ROOT = DOCS.parent

# A failing example fails the build, and so does one that runs longer than EXAMPLE_SECONDS (SIGALRM, armed before
# and disarmed after each example by sphinx-gallery's reset hook) or draws no figure (checked when the build ends).
# The limit covers a clean clone, where the first examples compile the numba kernels (51 s measured at load 6).
EXAMPLE_SECONDS = 180


def example_time_limit(gallery_conf, fname, when):
    """Arm a SIGALRM of EXAMPLE_SECONDS before an example runs, disarm it after (POSIX; elsewhere no limit)."""
    if hasattr(signal, "SIGALRM") and fname is not None:
        signal.signal(signal.SIGALRM, _example_timed_out)
        signal.alarm(EXAMPLE_SECONDS if when == "before" else 0)


def _example_timed_out(signum, frame):
    raise TimeoutError(f"a gallery example ran longer than {EXAMPLE_SECONDS} s (EXAMPLE_SECONDS in docs/sphinxext)")


_IMG = re.compile(r'<img[^>]*\ssrc="([^"?#]+)')  # the file: without Sphinx's "?v=<checksum>" of a rebuild


def missing_figures(outdir: Path) -> list[str]:
    """What the built HTML under ``outdir`` fails to show: an ``<img>`` whose file is not in the build, a gallery
    example page with no figure of its own (``sphx_glr_<example>_NNN``), or one whose figure is blank (one colour:
    an empty figure)."""
    from PIL import Image

    problems = []
    for page in sorted(outdir.rglob("*.html")):
        html = page.read_text(encoding="utf-8")
        where = page.relative_to(outdir)
        sources = [src for src in _IMG.findall(html) if not re.match(r"[a-z]+:", src)]
        problems += [f"{where}: no file {src}" for src in sources if not (page.parent / src).is_file()]
        if page.parent.name == "auto_examples" and page.stem.startswith("plot_"):
            own = [src for src in sources if Path(src).name.startswith(f"sphx_glr_{page.stem}_0")]
            if not own:
                problems.append(f"{where}: the example drew no figure")
            for src in own:
                if (page.parent / src).is_file():
                    with Image.open(page.parent / src) as image:
                        low, high = image.convert("L").getextrema()
                    if low == high:
                        problems.append(f"{where}: {src} is blank")
    return problems


_SCRIPT = re.compile(r'<script[^>]*\ssrc="([^"?#]+)')


def unrendered_math(outdir: Path) -> list[str]:
    """Pages with equations whose MathJax is not in the build (a CDN address needs the network to read them)."""
    problems = []
    for page in sorted(outdir.rglob("*.html")):
        html = page.read_text(encoding="utf-8")
        if 'class="math' not in html:
            continue
        mathjax = [src for src in _SCRIPT.findall(html) if "mathjax" in src.lower()]
        local = [src for src in mathjax if not re.match(r"[a-z]+:|//", src) and (page.parent / src).is_file()]
        if not local:
            problems.append(f"{page.relative_to(outdir)}: equations without a local MathJax (scripts: {mathjax})")
    return problems


def check_pages(app, exception):
    """Fail the HTML build when a page would show a broken image, an example page no figure, or equations no
    typesetting without the network."""
    if exception is None and app.builder.format == "html":
        problems = missing_figures(Path(app.outdir)) + unrendered_math(Path(app.outdir))
        if problems:
            raise RuntimeError("pages that would not show what they hold: " + "; ".join(problems))


_LINK = re.compile(r"\]\((?![a-z]+:|#|/)([^)\s#]+\.md)(#[^)\s]*)?\)")


def site_links(app, relative_path, parent_docname, content):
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


API_DIR = Path(__file__).resolve().parents[1] / "api"
CORE_DIR = Path(__file__).resolve().parents[2] / "safeguard_core"


def _section(module: str) -> str:
    title = f"``{module}``"
    return f"{title}\n{'-' * len(title)}\n\n.. automodule:: {module}\n"


def layer_api_pages(core: Path = CORE_DIR) -> dict[str, str]:
    """The API reference, one page per layer of the architecture map (``safeguard_core.layers``), in the map's
    order, each listing every module of its folder: ``{file name under docs/api: text}``, the index included."""
    from safeguard_core.layers import LAYERS

    pages = {}
    for layer in LAYERS:
        package = f"safeguard_core.{layer.name}"
        modules = sorted(f"{package}.{p.stem}" for p in (core / layer.name).glob("*.py") if not p.stem.startswith("_"))
        head = f"{layer.title}: ``{package}``"
        pages[f"{layer.name}.rst"] = (
            f"{head}\n{'=' * len(head)}\n\n{layer.holds}\n\n.. automodule:: {package}\n\n"
            + "\n".join(_section(m) for m in modules)
        )
    toc = "\n".join(f"   {layer.name}" for layer in LAYERS)
    pages["index.rst"] = (
        "API reference\n=============\n\n"
        "Generated from the docstrings, one page per layer of the :doc:`architecture map <../architecture>`, bottom "
        "first (a layer imports only the layers before it), then the reference plugins and the contrib "
        "distributions. The interfaces a plugin implements are in :mod:`safeguard_core.contract.kinds` (and, one "
        "per kind, in :doc:`../kinds/index`). This index and the layer pages are written by "
        "``docs/sphinxext/safeguard_docs.py`` from ``safeguard_core.layers``.\n\n"
        ".. automodule:: safeguard_core\n\n.. automodule:: safeguard_core.layers\n\n"
        f".. toctree::\n   :caption: The layers\n   :maxdepth: 2\n\n{toc}\n\n"
        ".. toctree::\n   :caption: Plugins\n   :maxdepth: 2\n\n"
        "   safeguard_reference\n   safeguard_ukf\n   safeguard_quadrotor\n   safeguard_probellipsoid\n"
    )
    return pages


def write_layer_api_pages(app=None) -> None:
    """Write :func:`layer_api_pages` into docs/api (only files whose text changed, so the build stays incremental)."""
    for name, text in layer_api_pages().items():
        path = API_DIR / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")


def setup(app):
    app.connect("builder-inited", write_layer_api_pages)
    app.connect("build-finished", check_pages)
    app.connect("include-read", site_links)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
