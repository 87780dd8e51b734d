"""Where numba keeps the compiled distance kernels when the checkout is not the user's (another user of a
root-installed copy, no home): a per-user folder under the temporary directory, never an error."""

from __future__ import annotations

import os
from pathlib import Path

from facerecon.fitting import _bvh


def test_no_writable_cache_gives_a_per_user_temporary_folder(monkeypatch, tmp_path):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "nonexistent"))
    monkeypatch.setattr(_bvh.tempfile, "gettempdir", lambda: str(tmp_path))
    monkeypatch.setattr(_bvh.os, "access", lambda path, mode: False)  # nothing is writable
    _bvh._cache_folder_for_numba()
    folder = Path(os.environ["NUMBA_CACHE_DIR"])
    assert folder.parent == tmp_path and folder.name.startswith("facerecon-numba-") and folder.is_dir()
    assert oct(folder.stat().st_mode & 0o777) == "0o700"


def test_a_writable_checkout_or_an_explicit_folder_is_left_alone(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    _bvh._cache_folder_for_numba()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "mine")
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setattr(_bvh.os, "access", lambda path, mode: True)
    _bvh._cache_folder_for_numba()
    assert "NUMBA_CACHE_DIR" not in os.environ
