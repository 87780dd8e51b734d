"""The one atomic writer: every file facerecon writes goes through a temporary file in the same folder and a
rename, so a reader (or a crash) never sees half a file and a failed write leaves the earlier file intact; and a
command's files go into their folder as one set (:func:`result_set`).

The temporary file is created with mode 0666 and the kernel applies the process umask itself, so the result has
the permissions a plainly created file would get, without reading or changing the umask (which is process-wide
and would race with other threads).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import secrets
import shutil
from collections.abc import Collection, Iterable, Iterator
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
    # the one the output will be made in, and an unnamed file is opened there to see that it can be (it vanishes
    # when closed, even if the process is killed; where the file system cannot, the permissions are asked).
    there = folder
    while not there.exists() and there != there.parent:
        there = there.parent
    if not there.is_dir():
        raise OutputError(folder, f"{there} is a file, not a folder")
    try:
        os.close(os.open(there, os.O_WRONLY | os.O_TMPFILE | getattr(os, "O_CLOEXEC", 0), 0o600))
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL):
            raise OutputError(folder, exc.strerror or str(exc)) from None
        if not os.access(there, os.W_OK | os.X_OK):
            raise OutputError(folder, os.strerror(errno.EACCES)) from None
    return folder


# --- results as a set -------------------------------------------------------------------------------------------
# A command's files are written into a staging folder inside the result folder and moved in together under a
# journal, so the folder holds either the earlier run's files or the new run's, never a mix: a failed write (disk
# full) leaves the earlier set whole, and a run killed while moving its files in is finished by the next facerecon
# command that looks at the folder (`settle`), which also removes what killed runs left behind. The folder itself
# is never swapped for another one, so a shell or a viewer that has it open keeps seeing it.
JOURNAL = ".facerecon-commit.json"
STAGING = ".facerecon-new-"


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive lock on `folder` (flock on the folder itself: no lock file is left behind)."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _finish(folder: Path, journal: dict) -> None:
    box = folder / journal["staging"]
    staging = box / journal["name"]
    for name in journal["remove"]:
        (folder / name).unlink(missing_ok=True)
    for name in journal["move"]:
        if (staging / name).exists():  # absent when an interrupted commit had moved it already
            os.replace(staging / name, folder / name)
    shutil.rmtree(box, ignore_errors=True)
    (folder / JOURNAL).unlink(missing_ok=True)


def settle(folder: str | Path) -> None:
    """Finish a commit of results into `folder` that a killed run left half done, and remove the staging
    folders and temporary files of runs that are no longer running. Readers of result folders call this first.

    Raises
    ------
    OutputError
        The interrupted commit cannot be finished (the folder became read-only), or its journal is damaged.
    """
    folder = Path(folder)
    journal_path = folder / JOURNAL
    if not folder.is_dir() or not (journal_path.exists() or any(folder.glob(f"{STAGING}*"))):
        return
    try:
        with _locked(folder):
            if journal_path.exists():
                try:
                    journal = json.loads(journal_path.read_text(encoding="utf-8"))
                    _finish(folder, journal)
                except (ValueError, KeyError, TypeError) as exc:
                    damaged = f"damaged commit journal ({exc}); remove it and run again"
                    raise OutputError(journal_path, damaged) from None
            for box in folder.glob(f"{STAGING}*"):
                pid = box.name[len(STAGING):].split("-", 1)[0]
                if not pid.isdigit() or not _alive(int(pid)):
                    shutil.rmtree(box, ignore_errors=True)
            for tmp in folder.glob(f".{JOURNAL}.*.part"):
                tmp.unlink(missing_ok=True)
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(folder, f"an interrupted write cannot be finished: {exc.strerror or exc}") from None


@contextlib.contextmanager
def result_set(folder: str | Path, *, replaces: Collection[str], reads: Collection[str] = ()) -> Iterator[Path]:
    """Yield a staging folder (empty but for `reads`) into which the block writes a command's files, by name;
    when the block ends without an exception they replace the files named in `replaces` in `folder` as one set
    (files of `folder` not named there are left alone). If the block fails, `folder` is as it was.

    `reads` are files of `folder` the writers need to read (linked into the staging folder, kept as they are).
    The staging folder has `folder`'s own name, so whatever a writer takes from its folder's name is right.

    Raises
    ------
    OutputError
        `folder` cannot be made or written, the disk is full, ... (one line naming the file or folder).
    """
    folder = Path(folder)
    check_writable_folder(folder)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(folder, exc.strerror or str(exc)) from None
    settle(folder)
    box = folder / f"{STAGING}{os.getpid()}-{secrets.token_hex(4)}"
    name = folder.resolve().name or "results"
    staging = box / name
    try:
        try:
            staging.mkdir(parents=True)
            for read in reads:
                if (folder / read).is_file():
                    _link_or_copy(folder / read, staging / read)
        except OSError as exc:
            raise OutputError(folder, exc.strerror or str(exc)) from None
        yield staging
        new = sorted(p.name for p in staging.iterdir())
        kept = {n for n in new if (folder / n).exists() and os.path.samefile(staging / n, folder / n)}  # `reads`
        journal = {"staging": box.name, "name": name, "move": [n for n in new if n not in kept],
                   "remove": sorted(n for n in set(replaces) - set(new) if (folder / n).exists())}  # fmt: skip
        with _locked(folder):
            atomic_write_bytes(folder / JOURNAL, [json.dumps(journal).encode("utf-8")])
            try:
                _finish(folder, journal)
            except OSError as exc:
                raise OutputError(folder, f"results half moved in ({exc.strerror or exc}); the next facerecon "
                                          "command on this folder finishes it") from None  # fmt: skip
    except BaseException as exc:
        if not (folder / JOURNAL).exists():  # a journal written means the new set is on its way in
            shutil.rmtree(box, ignore_errors=True)
            if created:
                with contextlib.suppress(OSError):
                    folder.rmdir()
        if isinstance(exc, OutputError) and exc.path.is_relative_to(staging):  # name the file the user knows
            raise OutputError(folder / exc.path.relative_to(staging), exc.problem) from None
        raise


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # a file system without hard links
        shutil.copy2(src, dst)
