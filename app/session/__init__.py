"""The session layer: one Qt-free case and the steps that fill it, shared by the command line, the benchmark,
``validate``, the tests and the workstation.

- :mod:`.case` — :class:`Case` (what is loaded, chosen and derived; what an edit made stale) and its choices;
- :mod:`.steps` — load, extract, detect, fit, refit, evaluate: ``(case, *, progress, cancel) -> object``;
- :mod:`.records` — the JSON records and files the commands write, made from the case's objects;
- :mod:`.folder` — a case saved as one folder and loaded back; the command folders read as cases;
- :mod:`.provenance` — input hashes and the environment every output records.

Nothing here prints, imports Qt or pyvista, or writes a file outside :mod:`.records` and :mod:`.folder`.
"""

from facerecon.volume.errors import Cancelled, FaceReconError
from facerecon.volume.progress import CancelToken

from .case import Case, ExtractChoice, FitChoice, Landmark, TableChoice
from .folder import is_case_folder, load_case, save_case

#: Landmarks the demo leaves out on the bundled sample (tooth-borne, and its jaws are edentulous; see docs/samples).
DEMO_EXCLUDE = ("spm2", "sbm2", "ol")

__all__ = ["Case", "ExtractChoice", "FitChoice", "Landmark", "TableChoice", "CancelToken", "Cancelled",
           "FaceReconError", "load_case", "save_case", "is_case_folder", "DEMO_EXCLUDE"]
