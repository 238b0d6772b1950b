"""Install tiny plugin distributions for tests: a real ``*.dist-info`` with ``entry_points.txt`` on sys.path.

This exercises the same ``importlib.metadata`` entry-point discovery a ``pip install`` would, without a
network or a build step.
"""

from __future__ import annotations

import shutil
from pathlib import Path

HERE = Path(__file__).parent / "toy_plugin"


def install_dist(
    target: Path, dist: str, entry_name: str, module: str, version: str = "1.0", source: str | None = None
) -> Path:
    """Put ``module`` into ``target`` (``source`` text, else ``toy_plugin/<module>.py``) and write
    ``<dist>-<version>.dist-info`` declaring its entry point."""
    target.mkdir(parents=True, exist_ok=True)
    if source is None:
        shutil.copy(HERE / f"{module}.py", target / f"{module}.py")
    else:
        (target / f"{module}.py").write_text(source)
    info = target / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text(f"[safeguard]\n{entry_name} = {module}\n")
    (info / "RECORD").write_text("")
    return target
