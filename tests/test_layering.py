"""The core (volume/, fitting/) loads no GUI or rendering code, even indirectly (app -> fitting -> volume)."""

from __future__ import annotations

import subprocess
import sys

import pytest

CORE_MODULES = [
    "facerecon.volume",
    "facerecon.volume.io",
    "facerecon.volume.dicom",
    "facerecon.volume.formats",
    "facerecon.volume.surfaces",
    "facerecon.volume.mesh",
    "facerecon.fitting",
]


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_module_loads_no_rendering(module):
    banned = ("PyQt6", "pyvista", "pyvistaqt", "vtkmodules.vtkRendering", "vtkmodules.vtkInteraction", "vtkmodules.qt")
    code = (
        f"import sys, importlib; importlib.import_module({module!r}); "
        f"print(','.join(sorted(m for m in sys.modules if m.startswith({banned!r}))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"{module} pulls in {out}"
