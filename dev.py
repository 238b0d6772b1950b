#!/usr/bin/env python3
"""Bootstrap and run safeguard-core with nothing but Python >= 3.10 and the package registries.

    python3 dev.py demo   # set up .venv (once), run the safeguarded rover demo -> results/demo/
    python3 dev.py test   # set up .venv (once), then every check CI runs, in order (see CHECKS below):
                          # lint, format, types, docs with the gallery, the whole test suite with line coverage
                          # (fails below 80 %), every public function of safeguard_core exercised
    python3 dev.py docs   # set up .venv (once), build the documentation site -> docs/_build/html/index.html

Setup installs torch first, pinned to the CPU build this project is tested with (``torch==2.13.0``;
override with SAFEGUARD_TORCH="torch==X" or SAFEGUARD_TORCH=skip), so that the project's own
``torch>=2.2`` range is already satisfied and pip never pulls a multi-GB CUDA build on its own.
Then ``pip install -e .[test]`` together with every distribution under ``contrib/`` (each is shaped like a third
party's plugin: its own ``pyproject.toml``, entry points and tests), all editable, in one pip call. A stamp file
makes later runs skip setup until one of those ``pyproject.toml`` files changes.

``test`` runs the steps of ``CHECKS`` from the repository root with the venv's tools (pinned in the ``test`` extra,
settings in ``pyproject.toml``), stops at the first that fails, and prints how long each step took. Arguments after
``test`` go to pytest only; with them, the ``exercised`` step (which reads the whole suite's coverage) is skipped.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = Path(os.environ.get("SAFEGUARD_VENV", ROOT / ".venv"))
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / ("python.exe" if os.name == "nt" else "python")
STAMP = VENV / ".safeguard-installed"
TORCH = os.environ.get("SAFEGUARD_TORCH", "torch==2.13.0")

# The main job: the most complete pipeline that exists (see README).
DEMO = ["safeguard", "run", "--out", "results/demo"]
# The Sphinx site (docs/conf.py): warnings are errors, and every warning is reported before the build fails; -E
# re-reads every page (a rebuild would not repeat the warnings of unchanged pages).
DOCS = ["sphinx-build", "-E", "-W", "--keep-going", "-b", "html", "docs", "docs/_build/html"]
TEST = ["pytest", "-n", "2", "-q", "--cov", "--cov-report=term"]  # coverage: [tool.coverage] in pyproject.toml
# What `python3 dev.py test` (and so CI) runs, in order: (name, command). TEST is the step named "tests".
CHECKS: list[tuple[str, list[str]]] = [
    ("lint", ["ruff", "check", "."]),
    ("format", ["ruff", "format", "--check", "."]),
    ("types", ["mypy"]),  # safeguard_core; settings (strict on the plugin interfaces) in [tool.mypy]
    ("docs", DOCS),
    ("tests", TEST),
    # every public function of safeguard_core ran in the tests step (reads its .coverage; tests/exercised.py)
    ("exercised", ["python", "-m", "tests.exercised"]),
]


def _run(cmd: list[str], **kw) -> None:
    print("+", " ".join(map(str, cmd)), flush=True)
    subprocess.run(cmd, check=True, **kw)


def contrib_dists() -> list[Path]:
    """The distributions under ``contrib/`` (folders with a ``pyproject.toml``), sorted by name."""
    return sorted(p.parent for p in (ROOT / "contrib").glob("*/pyproject.toml"))


def _fingerprint() -> str:
    h = hashlib.sha256((ROOT / "pyproject.toml").read_bytes())
    for dist in contrib_dists():
        h.update(str(dist.relative_to(ROOT)).encode())
        h.update((dist / "pyproject.toml").read_bytes())
    h.update(TORCH.encode())
    return h.hexdigest()


def setup() -> None:
    """Create the venv and install the project (skipped when the stamp matches)."""
    if sys.version_info < (3, 10):
        sys.exit(f"error: Python >= 3.10 is required, this is {sys.version.split()[0]}")
    if not PY.exists():
        print(f"creating virtual environment {VENV}", flush=True)
        venv.create(VENV, with_pip=True)
    if STAMP.exists() and STAMP.read_text() == _fingerprint():
        return
    pip = [str(PY), "-m", "pip", "install", "--disable-pip-version-check"]
    has_torch = subprocess.run([str(PY), "-c", "import torch"], capture_output=True).returncode == 0
    if TORCH != "skip" and not has_torch:
        _run(pip + [TORCH])
    editable = ["-e", f"{ROOT}[test]"]
    for dist in contrib_dists():
        editable += ["-e", str(dist)]
    _run(pip + editable)
    STAMP.write_text(_fingerprint())


COMMANDS = ("demo", "test", "docs", "setup")


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in COMMANDS:
        print(__doc__.strip())
        if argv and argv[0] not in ("-h", "--help"):
            got = f"got {argv[0]!r}"
            print(f"error: dev.py: expected a command ({', '.join(COMMANDS)}), {got}", file=sys.stderr)
        return 2
    setup()
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    # Small batched matrices never gain from BLAS threads, and idle OpenBLAS threads spinning against the
    # worker processes of the tests/campaign cost up to 30x on 2 cores (measured on scipy's DARE).
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    if argv[0] == "setup":
        return 0
    if argv[0] == "demo":
        return subprocess.run([str(BIN / DEMO[0])] + DEMO[1:] + argv[1:], cwd=ROOT, env=env).returncode
    if argv[0] == "docs":
        return subprocess.run([str(BIN / DOCS[0])] + DOCS[1:] + argv[1:], cwd=ROOT, env=env).returncode
    return run_checks(env, argv[1:])


def run_checks(env: dict[str, str], pytest_args: list[str]) -> int:
    """Run CHECKS in order, stop at the first failure, and print each step's wall time."""
    times: list[tuple[str, float, int]] = []
    rc = 0
    for name, cmd in CHECKS:
        if name == "exercised" and pytest_args:  # a subset of the tests ran: their coverage says nothing of the rest
            print("- exercised: skipped (pytest arguments given; it checks the whole suite's coverage)", flush=True)
            continue
        cmd = [str(BIN / cmd[0])] + cmd[1:] + (pytest_args if name == "tests" else [])
        print("+", " ".join(cmd), flush=True)
        start = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        times.append((name, time.perf_counter() - start, rc))
        if rc:
            break
    print("\nstep        seconds  result", flush=True)
    for name, sec, code in times:
        print(f"{name:<10} {sec:8.2f}  {'ok' if code == 0 else f'FAILED (exit {code})'}", flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
