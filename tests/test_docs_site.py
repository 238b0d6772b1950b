"""The documentation site (docs/conf.py, built by ``python3 dev.py docs`` and by the test command's ``docs`` step):
its API reference covers every module, every plugin kind has its page, and the site's extension
(docs/sphinxext/safeguard_docs.py) rewrites included links, stops slow examples and finds pages without their
figures. The build itself (warnings are errors) is the ``docs`` step of ``CHECKS``."""

import importlib.util
import re
import signal
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(ROOT))
import dev  # noqa: E402
from safeguard_core.contract.hooks import HOOK_OF_KIND  # noqa: E402

PACKAGES = {
    "safeguard_core": ROOT / "safeguard_core",
    "safeguard_reference": ROOT / "plugins" / "safeguard_reference",
    # every contrib distribution's packages (a new distribution needs its API page)
    **{p.name: p for p in sorted((ROOT / "contrib").glob("*/src/*")) if (p / "__init__.py").is_file()},
}
NOT_DOCUMENTED = {"safeguard_core.__main__"}  # running it is the command line; importing it would run it


def _conf():
    """The site's extension (docs/sphinxext/safeguard_docs.py), where conf.py's hooks live."""
    spec = importlib.util.spec_from_file_location("_safeguard_docs_ext", DOCS / "sphinxext" / "safeguard_docs.py")
    conf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conf)
    return conf


def _modules() -> set[str]:
    names = set()
    for pkg, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            if any(p.startswith("_") and p != "__init__" for p in parts):
                continue
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            names.add(".".join((pkg, *parts)))
    return names - NOT_DOCUMENTED


def test_api_reference_has_every_module():
    documented = set()
    for page in (DOCS / "api").glob("*.rst"):
        documented |= set(re.findall(r"^\.\. automodule:: (\S+)$", page.read_text(), re.M))
    modules = _modules()
    assert "safeguard_core.testing.sets" in modules and "safeguard_quadrotor.task" in modules
    assert sorted(modules - documented) == [], "modules missing from docs/api/*.rst"
    assert sorted(documented - modules) == [], "docs/api/*.rst names modules that do not exist"


def test_the_api_reference_is_one_page_per_layer_generated_from_the_map(tmp_path):
    """docs/api/<layer>.rst and the index are what the build writes from ``safeguard_core.layers`` (a module added
    without regenerating, or a page edited by hand, fails here); a layer's module shows up on its page alone."""
    from safeguard_core.layers import LAYERS

    pages = _conf().layer_api_pages()
    assert sorted(pages) == sorted([f"{layer.name}.rst" for layer in LAYERS] + ["index.rst"])
    for name, text in pages.items():
        assert (DOCS / "api" / name).read_text(encoding="utf-8") == text, f"docs/api/{name} is stale"
    # the generator lists what is in the folder: a new module appears on its layer's page
    core = tmp_path / "safeguard_core"
    for layer in LAYERS:
        (core / layer.name).mkdir(parents=True)
        (core / layer.name / "__init__.py").write_text("")
    (core / "analysis" / "new_bound.py").write_text("")
    fake = _conf().layer_api_pages(core)
    assert ".. automodule:: safeguard_core.analysis.new_bound" in fake["analysis.rst"]
    assert all("new_bound" not in t for n, t in fake.items() if n != "analysis.rst")


def test_the_architecture_page_draws_the_map_as_it_is():
    """docs/architecture.md names every layer in the map's order (diagram top first, table bottom first) and every
    module of each layer in that layer's table row."""
    from safeguard_core.layers import LAYERS

    text = (DOCS / "architecture.md").read_text(encoding="utf-8")
    diagram = re.search(r"```text\n(.*?)```", text, re.S).group(1)
    drawn = [line.split()[0] for line in diagram.splitlines() if line.strip() and line.split()[0].isidentifier()]
    assert drawn == [layer.name for layer in reversed(LAYERS)]
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| `(\w+)` \|[^|]*\|(.*)\|$", text, re.M)}
    assert list(rows) == [layer.name for layer in LAYERS]
    for layer in LAYERS:
        if layer.name == "cli":
            continue  # one cmd_* per command: the row says so
        modules = {p.stem for p in (ROOT / "safeguard_core" / layer.name).glob("*.py") if not p.stem.startswith("_")}
        missing = sorted(m for m in modules if f"`{m}`" not in rows[layer.name])
        assert missing == [], f"docs/architecture.md: the {layer.name} row does not name {missing}"


@pytest.mark.parametrize("kind", sorted(HOOK_OF_KIND))
def test_every_kind_has_a_page_with_its_hook(kind):
    page = DOCS / "kinds" / f"{kind.replace('_', '-')}.md"
    text = page.read_text()
    assert f"autofunction:: safeguard_core.contract.hooks.{HOOK_OF_KIND[kind]}" in text
    assert page.stem in (DOCS / "kinds" / "index.md").read_text().split("```{toctree}")[1]


def test_docs_step_runs_before_the_tests_with_warnings_as_errors():
    names = [name for name, _ in dev.CHECKS]
    assert names.index("docs") < names.index("tests")
    cmd = dict(dev.CHECKS)["docs"]
    assert cmd[0] == "sphinx-build" and "-W" in cmd and cmd[-2:] == ["docs", "docs/_build/html"]
    # and an unresolved cross-reference is a warning (nitpicky), except other libraries' and private names
    spec = importlib.util.spec_from_file_location("_safeguard_docs_conf_n", DOCS / "conf.py")
    site = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(site)
    assert site.nitpicky is True

    def ignored(target: str) -> bool:
        return any(re.fullmatch(pattern, target) for _, pattern in site.nitpick_ignore_regex)

    assert ignored("numpy.ndarray") and ignored("click.core.Group") and ignored("safeguard_reference.sets._Base")
    assert not ignored("safeguard_core.testing.check_set_typo") and not ignored("PluginError")


def test_included_links_point_at_the_site_pages():
    conf = _conf()
    text = [
        "A quadrotor for [safeguard-core](../../README.md), see [the EKF](../../docs/estimators.md#the-ekf), "
        "[the tests](tests/test_quadrotor.py), [web](https://example.org/x.md) and [here](#usage)."
    ]
    conf.site_links(None, Path("../contrib/safeguard-quadrotor/README.md"), "quadrotor", text)
    assert text[0] == (
        "A quadrotor for [safeguard-core](/index.md), see [the EKF](/estimators.md#the-ekf), "
        "[the tests](tests/test_quadrotor.py), [web](https://example.org/x.md) and [here](#usage)."
    )


def test_missing_figures_finds_broken_blank_and_missing_example_figures(tmp_path):
    from PIL import Image, ImageDraw

    conf = _conf()
    images = tmp_path / "_images"
    images.mkdir()
    drawn = Image.new("RGB", (40, 30), "white")
    ImageDraw.Draw(drawn).line((0, 0, 39, 29), fill="black")
    for name in ("run.png", "sphx_glr_plot_a_001.png"):
        drawn.save(images / name)
    Image.new("RGB", (40, 30), "white").save(images / "sphx_glr_plot_c_001.png")  # an empty figure
    (tmp_path / "auto_examples").mkdir()
    (tmp_path / "guide.html").write_text('<img alt="x" src="_images/run.png"/> <img src="https://example.org/a.png">')
    example = '<img class="sphx-glr" src="../_images/sphx_glr_plot_a_001.png">'
    (tmp_path / "auto_examples" / "plot_a.html").write_text(example)
    (tmp_path / "auto_examples" / "index.html").write_text("<p>gallery</p>")
    assert conf.missing_figures(tmp_path) == []
    (tmp_path / "guide.html").write_text('<img src="_images/gone.png">')
    (tmp_path / "auto_examples" / "plot_b.html").write_text(example)  # shows another example's figure only
    (tmp_path / "auto_examples" / "plot_c.html").write_text('<img src="../_images/sphx_glr_plot_c_001.png">')
    assert conf.missing_figures(tmp_path) == [
        "auto_examples/plot_b.html: the example drew no figure",
        "auto_examples/plot_c.html: ../_images/sphx_glr_plot_c_001.png is blank",
        "guide.html: no file _images/gone.png",
    ]


def test_unrendered_math_finds_pages_whose_mathjax_is_remote_or_missing(tmp_path):
    conf = _conf()
    (tmp_path / "_static" / "mathjax").mkdir(parents=True)
    (tmp_path / "_static" / "mathjax" / "tex-chtml.js").write_text("// MathJax")
    local = '<script defer="defer" src="_static/mathjax/tex-chtml.js"></script><span class="math">x</span>'
    (tmp_path / "math.html").write_text(local)
    rebuilt = local.replace(".js", ".js?v=20daa33d")  # Sphinx's checksum, once the file is in the build
    (tmp_path / "again.html").write_text(rebuilt)
    (tmp_path / "plain.html").write_text('<script src="https://cdn.example.org/mathjax/tex.js"></script><p>no math</p>')
    assert conf.unrendered_math(tmp_path) == []
    remote = '<script src="https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js"></script>'
    (tmp_path / "cdn.html").write_text(remote + '<div class="math notranslate">x</div>')
    (tmp_path / "gone.html").write_text(local.replace("tex-chtml", "tex-svg"))
    assert [p.split(":")[0] for p in conf.unrendered_math(tmp_path)] == ["cdn.html", "gone.html"]


def test_an_example_over_the_time_limit_is_stopped(monkeypatch):
    conf = _conf()
    monkeypatch.setattr(conf, "EXAMPLE_SECONDS", 1)
    conf.example_time_limit({}, "plot_slow.py", "before")
    try:
        with pytest.raises(TimeoutError, match="longer than 1 s"):
            import time

            time.sleep(3)
    finally:
        conf.example_time_limit({}, "plot_slow.py", "after")
    assert signal.alarm(0) == 0  # disarmed after the example
    # and the gallery arms it around every example, failing the build on an example error
    spec = importlib.util.spec_from_file_location("_safeguard_docs_conf", DOCS / "conf.py")
    site = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(site)
    gallery = site.sphinx_gallery_conf
    assert "safeguard_docs.example_time_limit" in gallery["reset_modules"]
    assert gallery["reset_modules_order"] == "both" and gallery["abort_on_example_error"] is True


def test_every_build_reruns_every_example():
    """sphinx-gallery skips an example whose source is unchanged since the last build and reuses its old output
    (docs/auto_examples/): a change to the library that breaks an example would pass ``dev.py docs`` / ``dev.py
    test`` on any checkout that was built before, and fail only on a clean clone."""
    spec = importlib.util.spec_from_file_location("_safeguard_docs_conf", DOCS / "conf.py")
    site = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(site)
    assert site.sphinx_gallery_conf.get("run_stale_examples") is True


def test_the_docs_step_rereads_every_page():
    """Sphinx keeps the pages it read in docs/_build/html/.doctrees and, without ``-E``, re-reads only the changed
    ones, so the warnings of unchanged pages are not reported again: a build that failed on a docstring's RST
    error passed when run a second time with the error still there."""
    assert "-E" in dict(dev.CHECKS)["docs"]
