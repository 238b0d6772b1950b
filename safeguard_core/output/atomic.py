"""Output files that are either complete or absent: write a temporary file, then ``os.replace`` it.

Every output of the commands (``campaign.json``, ``summary.json``, ``run.png``, ...) is written to a hidden
temporary file in the target's directory, flushed and fsync'd, and renamed over the target only when it is
complete. On a full disk or any other ``OSError`` the previous file stays as it was, the temporary file is
removed, and the caller gets one ``InputError`` line naming the file and the operating system's reason
(exit code 2). The rename is atomic on POSIX file systems: a reader sees the old file or the new one.

``Outputs`` stages several files and renames them together at the end, so that a failure while writing
any of them leaves every previous file of the set untouched. ``check_output_dir`` validates an output
directory (and the names that will be written into it) *without* creating anything, so that a command
can refuse bad input before it leaves a half-written directory behind.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import IO, Any, Callable, Union

from ..contract.errors import InputError

Content = Union[str, bytes, Callable[[IO[Any]], None]]


def os_reason(exc: OSError) -> str:
    """``"No space left on device"`` (the strerror), or the exception text when there is none."""
    return exc.strerror or str(exc) or type(exc).__name__


def output_error(path: str | os.PathLike[str], exc: OSError, action: str = "write") -> InputError:
    return InputError(f"cannot {action} {os.fspath(path)}: {os_reason(exc)}")


def _fsync_dir(directory: Path) -> None:
    """Make a rename durable; not every platform/file system can open a directory (then skip it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def _stage(path: Path, content: Content) -> Path:
    """Write ``content`` completely to a new temporary file next to ``path``; returns the temporary path.

    ``content`` is text (UTF-8), bytes, or a function that writes to the open binary file. On failure the
    temporary file is removed; an ``OSError`` becomes an ``InputError`` naming ``path``; other exceptions
    (a plotting error inside the writer function) propagate unchanged.
    """
    tmp = _temp_name(path)
    try:
        # O_EXCL: never follow or reuse an existing name; 0o666 & ~umask like an ordinary new file.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise output_error(path, exc) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            if isinstance(content, str):
                fh.write(content.encode("utf-8"))
            elif isinstance(content, (bytes, bytearray, memoryview)):
                fh.write(content)
            else:
                content(fh)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise output_error(path, exc) from None
        raise
    return tmp


def _commit(staged: list[tuple[Path, Path]]) -> None:
    """Rename every staged file over its target (then fsync the directories)."""
    try:
        for i, (tmp, path) in enumerate(staged):
            try:
                os.replace(tmp, path)
            except OSError as exc:
                raise output_error(path, exc) from None
    except BaseException:
        for tmp, _ in staged:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise
    for directory in {path.parent for _, path in staged}:
        _fsync_dir(directory)


def output_target(path: str | os.PathLike[str]) -> Path:
    """The file a write to ``path`` replaces: a symlink is followed (its target is rewritten, the link kept);
    anything that exists and is not a regular file (a FIFO, a device, a directory) is refused with one line.
    A rename over such a name would replace the node itself (``--out /dev/full`` replaced the device)."""
    p = Path(path)
    target = Path(os.path.realpath(p)) if p.is_symlink() else p
    if target.exists() and not target.is_file():
        raise InputError(f"cannot write {os.fspath(path)}: it exists and is not a regular file")
    return target


def write_atomic(path: str | os.PathLike[str], content: Content) -> None:
    """Write one file completely or not at all (see the module docstring)."""
    p = output_target(path)
    _commit([(_stage(p, content), p)])


class Outputs:
    """Stage several output files, then rename them into place together.

    ``add(name, content)`` writes a temporary file at once (an error there leaves every target untouched);
    ``commit()`` renames all of them. Used as a context manager, anything still staged when the block
    fails is removed.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        self._staged: list[tuple[Path, Path]] = []

    def add(self, name: str, content: Content) -> None:
        path = output_target(self.directory / name)
        self._staged.append((_stage(path, content), path))

    def commit(self) -> list[str]:
        staged, self._staged = self._staged, []
        _commit(staged)
        return [path.name for _, path in staged]

    def discard(self) -> None:
        staged, self._staged = self._staged, []
        for tmp, _ in staged:
            with contextlib.suppress(OSError):
                os.unlink(tmp)

    def __enter__(self) -> "Outputs":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.discard()


def check_output_dir(directory: str | os.PathLike[str], names: tuple[str, ...] = (), option: str = "--out") -> None:
    """Refuse (one ``InputError`` line) an output directory that cannot be used, creating nothing.

    ``directory`` must be a directory or not exist yet; the nearest existing ancestor must then be a
    writable directory. Each of ``names`` inside it must be a regular file or not exist (a directory
    with an output's name cannot be replaced).
    """
    d = Path(directory)
    shown = os.fspath(directory)
    if not shown.strip():
        raise InputError(f"{option}: expected a directory name, got {shown!r}")
    if d.exists() or d.is_symlink():
        if not d.is_dir():
            raise InputError(f"{option}: expected a directory, got {shown!r}, which is a file")
        if not os.access(d, os.W_OK | os.X_OK):
            raise InputError(f"{option}: expected a writable directory, got {shown!r} (permission denied)")
        for name in names:
            p = d / name
            if (p.exists() or p.is_symlink()) and not p.is_file():
                raise InputError(f"{option}: cannot write {p}: it exists and is not a regular file")
        return
    parent = d.parent  # the nearest existing ancestor, spelled as the user gave it (relative stays relative)
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{option}: cannot create {shown!r}: {os.fspath(parent)!r} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(
            f"{option}: cannot create {shown!r}: {os.fspath(parent)!r} is not writable (permission denied)"
        )


def make_output_dir(directory: str | os.PathLike[str], option: str = "--out") -> list[Path]:
    """``mkdir -p``; returns the directories it created (innermost last), so that a failure can remove them."""
    d = Path(directory)
    missing = []
    p = d.absolute()
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"{option}: expected a writable directory, got {os.fspath(directory)!r} ({os_reason(exc)})"
        ) from None
    return list(reversed(missing))


def remove_created(created: list[Path]) -> None:
    """Remove directories ``make_output_dir`` created, if they are (still) empty."""
    for p in reversed(created):
        with contextlib.suppress(OSError):
            p.rmdir()
