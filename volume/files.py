"""The one atomic writer: every file facerecon writes goes through a temporary file in the same folder and a
rename, so a reader (or a crash) never sees half a file and a failed write leaves the earlier file intact.

The temporary file is created with mode 0666 and the kernel applies the process umask itself, so the result has
the permissions a plainly created file would get, without reading or changing the umask (which is process-wide
and would race with other threads).
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterable, Iterator
from pathlib import Path

from .errors import OutputError


def _temporary(path: Path, suffix: str) -> tuple[int, Path]:
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}{suffix}")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path}: no free temporary name")  # pragma: no cover - 100 random collisions


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ".part") -> Iterator[Path]:
    """Yield a temporary path next to `path`, renamed onto `path` when the block ends without an exception and
    deleted otherwise. The block writes the temporary file by name.

    Raises
    ------
    OutputError
        The folder is not writable, the disk is full, ... (one line naming `path`).
    """
    path = Path(path)
    try:
        fd, tmp = _temporary(path, suffix)
        os.close(fd)
    except OSError as exc:
        raise OutputError(path, exc.strerror or str(exc)) from None
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise OutputError(path, exc.strerror or str(exc)) from None
        raise


def atomic_write_bytes(path: str | Path, chunks: Iterable[bytes]) -> None:
    """Write `chunks` to `path` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        for chunk in chunks:
            fh.write(chunk)


def readable(name: object) -> str:
    """`name` (a path, or text holding one) fit to show and to store as text: a file name that the locale could
    not decode (Python keeps its bytes as surrogates, e.g. ``Sch\\udcc3\\udca4del`` under LANG=C) is decoded as
    UTF-8, and whatever is still undecodable shows as U+FFFD."""
    text = str(name)
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return os.fsencode(text).decode("utf-8", "replace")


def check_writable_folder(folder: str | Path) -> Path:
    """Make sure `folder` is (or can be made) a folder this process can write into, before a long computation
    whose results would go there (nothing is created).

    Raises
    ------
    OutputError
        `folder` is a file, or cannot be created or written (read-only disk, permissions), in one line.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(folder, "it exists and is not a folder")
    # Nothing is created here (a run that fails later leaves no empty folder): the nearest folder that exists is
    # the one the output will be made in, and a file is written there and removed to see that it can be.
    there = folder
    while not there.exists() and there != there.parent:
        there = there.parent
    if not there.is_dir():
        raise OutputError(folder, f"{there} is a file, not a folder")
    try:
        fd, probe = _temporary(there / "write-test", ".probe")
        os.close(fd)
        probe.unlink()
    except OSError as exc:
        raise OutputError(folder, exc.strerror or str(exc)) from None
    return folder
