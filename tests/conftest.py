"""Shared fixtures: the real data folder, phantoms, and an up-front check of the rendering prerequisites."""

from __future__ import annotations

import ctypes.util
import os
from pathlib import Path

import pytest

os.environ.setdefault("QT_API", "pyqt6")

SHARED_DATA = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data").resolve()


def pytest_sessionstart(session: pytest.Session) -> None:
    # Without X/GL libraries VTK's first render segfaults instead of failing: say what is missing instead.
    missing = [lib for lib in ("GL", "EGL", "X11") if ctypes.util.find_library(lib) is None]
    if missing:
        pytest.exit(
            f"rendering libraries missing: lib{', lib'.join(missing)}; run `make test` as root "
            "(it installs libgl1 libegl1 libx11-6 ...) or see README.md",
            returncode=3,
        )


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED_DATA / "vhf-head").is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def vhf_mha(shared_data: Path) -> Path:
    return shared_data / "vhf-head" / "vhf_head_1mm.mha"


@pytest.fixture(scope="session")
def small_phantom():
    """A fast oblique, anisotropic phantom (about 0.3 M voxels)."""
    from tests.phantoms import head_phantom

    return head_phantom(scale=0.5, spacing=(1.9, 1.6, 2.4))


@pytest.fixture(scope="session")
def phantom():
    """The full-size oblique, anisotropic phantom (about 4 M voxels; built once per session)."""
    from tests.phantoms import head_phantom

    return head_phantom()
