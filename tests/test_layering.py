"""Layering: the core (volume/, fitting/) and the session layer load no GUI or rendering code, even indirectly;
every error a user can cause derives from one base; core messages name no command-line flags; rendering leaves
pyvista's module-wide off-screen flag alone (pyvistaqt's interactors in a GUI process read it).

The import direction itself (cli -> bench -> jobs -> report -> render -> session -> fitting -> volume) is
import-linter's `layers` contract in pyproject.toml, run by `make lint`.
"""

from __future__ import annotations

import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import facerecon.fitting
import facerecon.session
import facerecon.volume

QT_FREE = sorted(
    {pkg.__name__ for pkg in (facerecon.volume, facerecon.fitting, facerecon.session)}
    | {f"{pkg.__name__}.{m.name}" for pkg in (facerecon.volume, facerecon.fitting, facerecon.session)
       for m in pkgutil.iter_modules(pkg.__path__)}
)  # fmt: skip
BANNED = ("PyQt6", "pyvista", "pyvistaqt", "vtkmodules.vtkRendering", "vtkmodules.vtkInteraction", "vtkmodules.qt")


def test_every_core_and_session_module_is_checked():
    assert "facerecon.session.steps" in QT_FREE and "facerecon.fitting.autolandmarks" in QT_FREE
    assert "facerecon.volume.dicom" in QT_FREE and len(QT_FREE) > 25


@pytest.mark.parametrize("module", QT_FREE)
def test_core_and_session_modules_load_no_rendering(module):
    code = (
        f"import sys, importlib; importlib.import_module({module!r}); "
        f"print(','.join(sorted(m for m in sys.modules if m.startswith({BANNED!r}))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"{module} pulls in {out}"


def test_every_user_error_has_the_one_base():
    import inspect

    from facerecon.session import FaceReconError

    errors = []
    for name in QT_FREE:
        mod = __import__(name, fromlist=["_"])
        errors += [c for _, c in inspect.getmembers(mod, inspect.isclass)
                   if c.__module__ == name and c.__name__.endswith("Error")]  # fmt: skip
    assert len(errors) >= 12
    assert [c.__name__ for c in errors if not issubclass(c, FaceReconError)] == []


def flags_in_strings(source: str) -> list[str]:
    """Command-line flags (``--series``) inside the string literals of a Python source."""
    import io
    import tokenize

    flag = re.compile(r"(?<![\w-])--[a-z][a-z-]+")
    return [m for tok in tokenize.generate_tokens(io.StringIO(source).readline)
            if tok.type in (tokenize.STRING, getattr(tokenize, "FSTRING_MIDDLE", -1))
            for m in flag.findall(tok.string)]  # fmt: skip


def test_core_messages_name_no_command_line_flags():
    """The core names parameters as the API does (`series_uid`); the command line shows its own flags."""
    assert flags_in_strings('raise VolumeError(p, "pick one with --series")') == ["--series"]  # the check works
    hits = {}
    for pkg in (facerecon.volume, facerecon.fitting, facerecon.session):
        for path in Path(pkg.__path__[0]).glob("*.py"):
            found = flags_in_strings(path.read_text(encoding="utf-8"))
            if found:
                hits[path.name] = found
    assert hits == {}


def test_rendering_leaves_pyvistas_global_off_screen_flag_alone(tmp_path):
    import numpy as np
    import pyvista as pv

    from facerecon.render import render_skull_in_skin
    from facerecon.volume.mesh import Mesh

    before = pv.OFF_SCREEN
    sphere = pv.Sphere(radius=50.0)
    mesh = Mesh(np.asarray(sphere.points, float), sphere.faces.reshape(-1, 4)[:, 1:])
    render_skull_in_skin(mesh, mesh, tmp_path / "p.png", window_size=(200, 100))
    assert (tmp_path / "p.png").read_bytes().startswith(b"\x89PNG")
    assert pv.OFF_SCREEN == before
