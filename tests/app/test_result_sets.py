"""A command's files go into their folder as one set: a run that fails while writing (a file too large for the
disk's limit, a full disk) leaves the earlier set whole, a run killed at any moment leaves the earlier set or the
new one — never a mix — and what a killed run left behind is cleaned up by the next command on the folder."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from facerecon.cli import main
from facerecon.session.folder import CaseFolderError, case_from_extract_folder
from facerecon.volume.errors import OutputError
from facerecon.volume.files import JOURNAL, STAGING, atomic_path, atomic_write_bytes, result_set, settle
from facerecon.volume.formats import write_metaimage
from tests.phantoms import head_phantom


def _contents(folder: Path) -> dict[str, str]:
    """Every entry of `folder` (hidden ones too, recursively) with its SHA-256."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "<dir>"
            for p in sorted(folder.rglob("*"))}  # fmt: skip


def _write_set(folder: Path, tag: str, names: tuple[str, ...]) -> None:
    with result_set(folder, replaces=names) as staged:
        for name in names:
            atomic_write_bytes(staged / name, [f"{tag}:{name}\n".encode() * 1000])


NAMES = ("skin.ply", "skull.ply", "preview.png", "extract.json")


def test_a_failed_run_leaves_the_earlier_set_and_nothing_else(tmp_path):
    folder = tmp_path / "out"
    _write_set(folder, "old", NAMES)
    (folder / "notes.txt").write_text("the user's own file")
    before = _contents(folder)
    with pytest.raises(RuntimeError), result_set(folder, replaces=NAMES) as staged:
        atomic_write_bytes(staged / "skin.ply", [b"new"])
        raise RuntimeError("the preview could not be rendered")
    assert _contents(folder) == before
    with pytest.raises(OutputError) as err, result_set(folder, replaces=NAMES) as staged:
        atomic_write_bytes(staged / "skin.ply", [b"new"])
        with atomic_path(staged / "skull.ply") as tmp:
            tmp.write_bytes(b"half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert str(err.value) == f"{folder / 'skull.ply'}: cannot write: No space left on device"  # the real name
    assert _contents(folder) == before


def test_a_new_set_replaces_its_own_files_and_no_others(tmp_path):
    folder = tmp_path / "out"
    _write_set(folder, "old", NAMES)
    (folder / "notes.txt").write_text("the user's own file")
    with result_set(folder, replaces=NAMES) as staged:  # a run that makes no preview this time
        for name in ("skin.ply", "skull.ply", "extract.json"):
            atomic_write_bytes(staged / name, [b"new"])
    assert sorted(p.name for p in folder.iterdir()) == ["extract.json", "notes.txt", "skin.ply", "skull.ply"]
    assert (folder / "skin.ply").read_bytes() == b"new" and (folder / "notes.txt").read_text() == "the user's own file"


def test_a_run_that_fails_before_writing_creates_no_folder(tmp_path):
    folder = tmp_path / "new" / "out"
    with pytest.raises(RuntimeError), result_set(folder, replaces=NAMES):
        raise RuntimeError("the computation failed")
    assert not folder.exists()


KILLER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from facerecon.volume import files

    calls, kill_at = [0], int(sys.argv[2])
    real = {"replace": os.replace, "unlink": Path.unlink}

    def counted(name):
        def call(*args, **kwargs):
            calls[0] += 1
            if calls[0] == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return real[name](*args, **kwargs)
        return call

    os.replace = counted("replace")
    Path.unlink = counted("unlink")
    names = ("skin.ply", "skull.ply", "preview.png", "extract.json")
    with files.result_set(Path(sys.argv[1]), replaces=names) as staged:
        for name in ("skin.ply", "skull.ply", "extract.json"):  # the new run makes no preview
            files.atomic_write_bytes(staged / name, [f"new:{name}".encode()])
    print(calls[0])
""")


def test_a_run_killed_at_any_rename_leaves_the_old_set_or_the_new_one(tmp_path):
    """SIGKILL at every file system step of the second run's writing and commit (each rename and removal in
    turn): after the next command settles the folder it holds exactly one run's set, and nothing else."""
    folder, new_folder = tmp_path / "out", tmp_path / "reference"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    run = [sys.executable, "-c", KILLER]
    done = subprocess.run([*run, str(new_folder), "0"], env=env, capture_output=True, text=True, check=True)
    steps = int(done.stdout)
    assert steps >= 6  # three files written and renamed, then moved in, the preview removed, the journal removed
    _write_set(tmp_path / "old", "old", NAMES)
    old, new = _contents(tmp_path / "old"), _contents(new_folder)
    outcomes = set()
    for kill_at in range(1, steps + 1):
        _write_set(folder, "old", NAMES)
        proc = subprocess.run([*run, str(folder), str(kill_at)], env=env, capture_output=True)
        assert proc.returncode == -signal.SIGKILL, proc.stderr
        settle(folder)
        found = _contents(folder)
        assert found in (old, new), (kill_at, found)
        outcomes.add("old" if found == old else "new")
    assert outcomes == {"old", "new"}  # kills before the journal keep the old set, after it finish the new one


def test_a_damaged_journal_is_one_line(tmp_path):
    folder = tmp_path / "out"
    _write_set(folder, "old", NAMES)
    (folder / JOURNAL).write_text("{not json")
    with pytest.raises(OutputError, match=r"out/\.facerecon-commit\.json: cannot write: damaged commit journal"):
        settle(folder)


def test_a_staging_folder_of_a_live_run_is_left_alone(tmp_path):
    folder = tmp_path / "out"
    _write_set(folder, "old", NAMES)
    live = folder / f"{STAGING}{os.getpid()}-0000abcd"
    dead = folder / f"{STAGING}999999999-0000abcd"  # beyond the kernel's pid range: no such process
    for box in (live, dead):
        (box / "out").mkdir(parents=True)
    settle(folder)
    assert live.is_dir() and not dead.exists()


# --- whole commands --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def phantom_ct(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ct") / "phantom.mha"
    write_metaimage(head_phantom(spacing=(2.0, 2.0, 2.0)).volume, path)
    return path


def _extract_set(folder: Path) -> float:
    """The skin level of the one run whose files `folder` holds, checked against that run's record: exactly its
    files, each with the hash the record gives, and nothing else."""
    record = json.loads((folder / "extract.json").read_text())
    assert sorted(_contents(folder)) == sorted([*record["outputs"], "extract.json"])
    found = {n: h for n, h in _contents(folder).items() if n != "extract.json"}
    assert found == record["outputs_sha256"]
    return record["parameters"]["skin_hu_given"]


def test_extract_killed_at_random_moments_leaves_one_set(phantom_ct, tmp_path):
    """The real command, killed at seeded random moments of a run with another skin level."""
    folder = tmp_path / "out"
    cmd = [sys.executable, "-m", "facerecon", "extract", str(phantom_ct), "--out", str(folder), "--no-preview"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    t0 = time.perf_counter()
    subprocess.run([*cmd, "--skin-hu", "-300"], env=env, check=True, capture_output=True)
    whole = time.perf_counter() - t0
    seen = set()
    for delay in np.random.default_rng(15).uniform(0.5, 1.1, size=5) * whole:
        proc = subprocess.Popen([*cmd, "--skin-hu", "-200"], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)  # fmt: skip
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        case_from_extract_folder(folder)  # the next command on the folder settles it
        level = _extract_set(folder)
        seen.add(level)
        if level == -200:  # back to the old set for the next try
            subprocess.run([*cmd, "--skin-hu", "-300"], env=env, check=True, capture_output=True)
    assert seen <= {-300.0, -200.0}


def test_extract_that_cannot_write_a_file_keeps_the_earlier_result(phantom_ct, tmp_path):
    """A real write failure of the operating system (the file size limit, EFBIG, as a full disk gives ENOSPC):
    one line naming the file, exit 2, the earlier set untouched and nothing left behind."""
    folder = tmp_path / "out"
    cmd = [sys.executable, "-m", "facerecon", "extract", str(phantom_ct), "--out", str(folder), "--no-preview"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    before = _contents(folder)
    limit = min((folder / n).stat().st_size for n in ("skin.ply", "skull.ply")) // 2
    limited = ("import resource, signal, sys, runpy; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
               f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
               "sys.argv = ['facerecon'] + sys.argv[1:]; "
               "runpy.run_module('facerecon', run_name='__main__')")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", limited, *cmd[3:], "--skin-hu", "-200"], env=env,
                          capture_output=True, text=True)  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"facerecon: error: {folder}/sk") and "File too large" in lines[0], lines[0]
    assert _contents(folder) == before


def test_a_file_from_another_run_is_refused(phantom_ct, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["extract", str(phantom_ct), "--out", str(a), "--no-preview"]) == 0
    assert main(["extract", str(phantom_ct), "--out", str(b), "--no-preview", "--bone-hu", "500"]) == 0
    (a / "skull.ply").write_bytes((b / "skull.ply").read_bytes())
    with pytest.raises(CaseFolderError, match="skull.ply: not the file extract.json describes"):
        case_from_extract_folder(a)
    record = json.loads((b / "extract.json").read_text())
    assert set(record["outputs_sha256"]) == {"skin.ply", "skull.ply", "registration.npz"}


def test_the_report_is_not_written_into_a_case_folder(tmp_path):
    """A case folder's reconstruction.ply, guides.json, ... are the case's own: the workstation's Write report
    must not replace them with the commands' files."""
    from facerecon import jobs

    folder = tmp_path / "case"
    folder.mkdir()
    (folder / "case.json").write_text("{}")
    (folder / "reconstruction.ply").write_bytes(b"the case's own")
    with pytest.raises(OutputError, match="it is a case folder"):
        jobs.write_case_report(None, folder)
    assert (folder / "reconstruction.ply").read_bytes() == b"the case's own"
