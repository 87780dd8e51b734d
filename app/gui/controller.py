"""The workstation's Logic (3D Slicer's Widget / Logic split): one session case, the steps run off the GUI
thread with progress and cancel, edits with undo and redo, and the autosave. Widgets call this and listen to its
signals; it calls only :mod:`facerecon.session` and :mod:`facerecon.jobs`, the same code as the command line."""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PyQt6.QtCore import QObject, QTimer, pyqtSignal
from PyQt6.QtGui import QUndoCommand, QUndoStack

from facerecon.fitting.expressions import jacobians
from facerecon.fitting.hints import load_guides
from facerecon.fitting.landmarks import read_fcsv, read_markups, write_fcsv, write_markups
from facerecon.fitting.reconstruct import fitted_map
from facerecon.session import Cancelled, CancelToken, Case, FaceReconError, load_case, records, save_case, steps
from facerecon.session.case import Landmark, TableChoice
from facerecon.session.folder import is_case_folder
from facerecon.session.provenance import sha256_file
from facerecon.session.records import described_landmarks
from facerecon.session.steps import StepError
from facerecon.volume.mesh import Mesh
from facerecon.volume.sample import MeshSections


class _Bridge(QObject):
    """Signals a worker thread emits; Qt delivers them on the GUI thread."""

    progress = pyqtSignal(float, str)
    finished = pyqtSignal(str, object)
    failed = pyqtSignal(str, str, str)  # step, one-line message, details


class CaseController(QObject):
    caseOpened = pyqtSignal()
    surfacesChanged = pyqtSignal()
    landmarksChanged = pyqtSignal()
    guidesChanged = pyqtSignal()
    reconstructionChanged = pyqtSignal()
    expressionChanged = pyqtSignal()
    comparisonChanged = pyqtSignal()
    busyChanged = pyqtSignal(bool)
    progress = pyqtSignal(float, str)
    failed = pyqtSignal(str, str)  # one-line message, details
    message = pyqtSignal(str)
    saved = pyqtSignal(str)

    def __init__(self) -> None:
        super().__init__()
        self.case = Case()
        self.case_dir: Path | None = None
        self.undo = QUndoStack(self)
        self.sections: dict[str, MeshSections] = {}
        self.busy: str | None = None
        self._cancel: CancelToken | None = None
        self._queue: list[tuple[str, Callable]] = []
        self._bridge = _Bridge()
        self._bridge.progress.connect(self.progress)
        self._bridge.finished.connect(self._finished)
        self._bridge.failed.connect(self._failed)
        self._autosave = QTimer(self)
        self._autosave.setSingleShot(True)
        self._autosave.setInterval(200)
        self._autosave.timeout.connect(self.save_now)
        self.last_step_s: dict[str, float] = {}
        # The expression shown on the fitted head (shape weights; {} = the fit as it is) and its pose.
        self.expression: dict[str, float] = {}
        self.posed = None
        self._poser: tuple[tuple, object] | None = None  # ((the fit, the registration) it is for, its Poser)
        self._look: tuple[object, records.Look] | None = None  # (the fit it is for, its eyes and mouth opening)
        # Connected first, so the views see the new fit already posed (live refits skip the bone guard: 0.4-1.1 s).
        self.reconstructionChanged.connect(lambda: self._repose(clear_bone=False))

    # --- opening --------------------------------------------------------------------------------------------
    def open(self, path: str | Path, *, case_dir: str | Path | None = None, landmarks: str | Path | None = None,
             automatic: bool = True) -> None:  # fmt: skip
        """Open a CT (DICOM folder, volume file) or a case folder. A CT is extracted, given its landmarks (from
        `landmarks`, or placed automatically as a first guess) and fitted, in the background."""
        self.cancel()
        path = Path(path)
        self.undo.clear()
        if is_case_folder(path):
            self.case = load_case(path)
            self.case_dir = Path(case_dir) if case_dir else path
        else:
            self.case = Case.open(path)
            self.case_dir = Path(case_dir) if case_dir else None
        self.sections = {}
        self.caseOpened.emit()
        self._queue = []
        self.save_now()  # the case folder exists as soon as the case is open
        if self.case.surfaces is None or not self.case.is_current("surfaces"):
            self.enqueue("extract", steps.extract)
        elif self.case.volume is None and self.case.input is not None and self.case.input.exists():
            self.enqueue("load", steps.load)
        if landmarks is not None:
            self.import_landmarks(landmarks)
        elif automatic and not self.case.defined_landmarks():
            self.detect()
        if self.case.reconstruction is None or not self.case.is_current("reconstruction"):
            self.fit()
        self._next()
        self.schedule_save()

    def _fit_if_possible(self, case: Case, *, progress, cancel):
        if case.defined_landmarks():
            return steps.fit(case, progress=progress, cancel=cancel)
        return None

    # --- background steps -----------------------------------------------------------------------------------
    def enqueue(self, name: str, fn: Callable) -> None:
        """Run the step `fn(case, *, progress, cancel)` after those already queued, off the GUI thread."""
        self._queue.append((name, fn))
        if self.busy is None:
            self._next()

    def _next(self) -> None:
        if self.busy is not None or not self._queue:
            return
        name, fn = self._queue.pop(0)
        self.busy = name
        self._cancel = CancelToken()
        self.busyChanged.emit(True)
        case, token, bridge = self.case, self._cancel, self._bridge
        started = time.perf_counter()

        def work() -> None:
            try:
                result = fn(case, progress=lambda f, m: bridge.progress.emit(float(f), f"{name}: {m}"), cancel=token)
            except Cancelled:
                bridge.failed.emit(name, "", "cancelled")
            except FaceReconError as exc:
                bridge.failed.emit(name, str(exc).splitlines()[0], traceback.format_exc())
            except Exception as exc:  # a bug: one line in the dialog, the traceback under Details
                bridge.failed.emit(name, f"internal error in {name}: {type(exc).__name__}: {exc}",
                                   traceback.format_exc())  # fmt: skip
            else:
                self.last_step_s[name] = time.perf_counter() - started
                bridge.finished.emit(name, result)

        threading.Thread(target=work, name=f"facerecon-{name}", daemon=True).start()

    def cancel(self) -> None:
        """Stop the running step (it leaves the case as it was) and drop the queued ones."""
        self._queue = []
        if self._cancel is not None:
            self._cancel.cancel()

    def wait(self, timeout_s: float = 120.0) -> bool:
        """Process events until no step runs or is queued (tests, --screenshot)."""
        from PyQt6.QtWidgets import QApplication

        end = time.perf_counter() + timeout_s
        while (self.busy is not None or self._queue) and time.perf_counter() < end:
            QApplication.processEvents()
            time.sleep(0.005)
        QApplication.processEvents()
        if self._autosave.isActive():  # the autosave due after the last step: now
            self._autosave.stop()
            self.save_now()
        return self.busy is None and not self._queue

    def _finished(self, name: str, result) -> None:
        import gc

        gc.freeze()  # what a step made lives long: keep it out of the collector's scans (pauses of ~0.1 s)
        self.busy = None
        self.busyChanged.emit(False)
        if name in ("extract", "load"):
            self.sections = {}
            self.surfacesChanged.emit()
            if name == "extract" and self.case.surfaces is not None:
                from facerecon.session.records import left_out

                told = left_out(self.case.surfaces.info)
                if told:
                    self.message.emit("left out: " + "; ".join(told))
        if name == "detect":
            self.landmarksChanged.emit()
            self.guidesChanged.emit()
        if name == "fit" and self.case.reconstruction is not None:
            from facerecon.session.records import fit_left_out

            told = fit_left_out(self.case.reconstruction)
            if told:
                self.message.emit(f"fit: {told}")
        if name in ("fit", "detect", "extract"):
            self.reconstructionChanged.emit()
        if name == "evaluate":
            self.comparisonChanged.emit()
        if name == "register" and self.expression:
            self._repose(clear_bone=True)
            self.expressionChanged.emit()
        self.progress.emit(1.0, f"{name}: done")
        self.schedule_save()
        self._next()

    def _failed(self, name: str, message: str, details: str) -> None:
        self.busy = None
        self.busyChanged.emit(False)
        self._queue = []
        if details == "cancelled":
            self.message.emit(f"{name} cancelled; the case is as it was")
            self.progress.emit(0.0, f"{name}: cancelled")
        else:
            self.failed.emit(message, details)

    # --- what the views draw --------------------------------------------------------------------------------
    def section(self, layer: str) -> MeshSections | None:
        """The mesh of `layer` (skull, skin, reconstruction) sorted for cutting (built once per mesh)."""
        c = self.case
        mesh = {"skull": c.surfaces.skull if c.surfaces else None, "skin": c.surfaces.skin if c.surfaces else None,
                "reconstruction": c.reconstruction.mesh if c.reconstruction else None}.get(layer)  # fmt: skip
        if mesh is None or not len(mesh.faces):
            return None
        cached = self.sections.get(layer)
        if cached is None or cached.mesh is not mesh:
            cached = self.sections[layer] = MeshSections(mesh)
        return cached

    def needles(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Each fitted landmark's depth needle: skull point -> skin target (LPS mm)."""
        r = self.case.reconstruction
        if r is None:
            return {}
        out = {}
        for name in r.skull_landmarks.names:
            if name in r.skin_targets and name in r.skull_landmarks:
                out[name] = (r.skull_landmarks[name], r.skin_targets[name])
        return out

    # --- edits (undoable) -----------------------------------------------------------------------------------
    def _editable(self) -> bool:
        if self.busy in ("detect", "extract", "load"):
            self.message.emit(f"wait for {self.busy} to finish (or cancel it) before editing landmarks")
            return False
        return True

    def move_landmark(self, name: str, point_lps, *, final: bool = True, before: Landmark | None = None) -> None:
        """Place or move landmark `name`. While dragging (`final` false) the face follows by the fast refit;
        on release an undoable command is recorded (with the landmark as it was when the drag began)."""
        if not self._editable():
            return
        old = before if before is not None else self.case.landmarks[name]
        if final:
            self.undo.push(_LandmarkEdit(self, name, old, Landmark(name, np.asarray(point_lps, float), "placed",
                                                                   None, "placed by the examiner")))
        else:
            self._apply_landmark(Landmark(name, np.asarray(point_lps, float), "placed", None,
                                          "placed by the examiner"), save=False)  # fmt: skip

    def clear_landmark(self, name: str) -> None:
        if not self._editable():
            return
        self.undo.push(_LandmarkEdit(self, name, self.case.landmarks[name], Landmark(name)))

    def _apply_landmark(self, lm: Landmark, *, save: bool = True) -> None:
        case = self.case
        case.set_landmark(lm)  # exactly as given (an undo back to an automatic point keeps its confidence)
        if self.busy is None and case.reconstruction is not None:
            if lm.defined:
                self.refit(lambda: steps.refit(case, lm.name))  # the live path: tens of ms
            else:
                self.fit()  # one landmark fewer: a full fit, in the background
        self.landmarksChanged.emit()
        if save:
            self.schedule_save()

    def move_guide(self, name: str, point_lps, *, final: bool = True, before=None) -> None:
        """Move hint guide `name` (paper Fig. 7); as :meth:`move_landmark`: live while dragging, one undoable
        command on release (`before`: the point when the drag began)."""
        if not self._editable():
            return
        case = self.case
        old = before if before is not None else (None if case.guides is None else case.guides.points.get(name))
        if final:
            self.undo.push(_GuideEdit(self, name, old, np.asarray(point_lps, float)))
        else:
            self._apply_guide(name, np.asarray(point_lps, float), save=False)

    def _apply_guide(self, name: str, point, *, save: bool = True) -> None:
        case = self.case
        if point is None:
            case.remove_guide(name)
        elif self.busy is None and case.reconstruction is not None:
            self.refit(lambda: steps.refit(case, guide=name, guide_point_lps=point))
        else:
            case.move_guide(name, point)
        self.guidesChanged.emit()
        if save:
            self.schedule_save()

    def refit(self, fn: Callable) -> None:
        t = time.perf_counter()
        try:
            fn()
        except FaceReconError as exc:
            self.failed.emit(str(exc).splitlines()[0], traceback.format_exc())
            return
        self.last_step_s["refit"] = time.perf_counter() - t
        self.reconstructionChanged.emit()

    def set_table(self, choice: TableChoice) -> None:
        self.case.set_table_choice(choice)
        self.fit()

    def set_face_model(self, face_model: str) -> None:
        """The face prior fitted before the warp ("ict" or "none"); fits again."""
        self.case.set_fit_choice(dataclasses.replace(self.case.fit_choice, face_model=face_model))
        self.fit()

    def fit(self) -> None:
        self.enqueue("fit", self._fit_if_possible)

    def detect(self) -> None:
        self.enqueue("detect", steps.detect)

    def evaluate(self) -> None:
        self.enqueue("evaluate", steps.evaluate)

    # --- files ----------------------------------------------------------------------------------------------
    def import_guides(self, path: str | Path) -> None:
        """Take the hint guides of a ``guides.json`` (as `facerecon landmarks` writes it)."""
        path = Path(path)
        self.case.set_guides(load_guides(path), {"kind": "file", "path": str(path.resolve()),
                                                 "sha256": sha256_file(path)})  # fmt: skip
        self.guidesChanged.emit()
        if self.case.reconstruction is not None:
            self.fit()
        self.schedule_save()

    def import_landmarks(self, path: str | Path) -> None:
        """Take the skull landmarks of a 3D Slicer file (.mrk.json or .fcsv), or the guides of a guides.json."""
        path = Path(path)
        if path.name.endswith("guides.json"):
            self.import_guides(path)
            return
        lm = read_fcsv(path) if path.suffix.lower() == ".fcsv" else read_markups(path)
        ignored = self.case.set_landmark_set(lm, {"kind": "file", "path": str(path.resolve()),
                                                  "sha256": sha256_file(path)})  # fmt: skip
        self.undo.clear()
        self.landmarksChanged.emit()
        if ignored:
            self.message.emit(f"{path.name}: {len(ignored)} points are not skull landmarks and were left out")
        if self.case.surfaces is not None and self.busy is None:
            self.fit()
        self.schedule_save()

    def export_landmarks(self, path: str | Path) -> None:
        path = Path(path)
        lm = described_landmarks(self.case)
        if path.suffix.lower() == ".fcsv":
            write_fcsv(lm, path)
        else:
            write_markups(lm, path, name="skull landmarks", provenance={"tool": "facerecon gui"})
        self.message.emit(f"wrote {path}")

    def schedule_save(self) -> None:
        if self.case_dir is not None:
            self._autosave.start()

    def save_now(self) -> None:
        """Write the case folder (atomically, changed files only); called 200 ms after the last change."""
        if self.case_dir is None or self.case.input is None:
            return
        if self.busy is not None:  # a step is filling the case: save when it is done
            return
        try:
            save_case(self.case, self.case_dir)
        except FaceReconError as exc:
            self.failed.emit(f"autosave failed: {exc}", traceback.format_exc())
            return
        self.saved.emit(str(self.case_dir))


    # --- expressions ----------------------------------------------------------------------------------------
    def poser(self):
        """The :class:`~facerecon.fitting.expressions.Poser` of the current fit (made once per fit, ~0.4 s: the
        fit's Jacobians, the jaw's hinge, the skull as the bone guard)."""
        r = self.case.reconstruction
        if r is None:
            raise StepError("no reconstruction yet: the expressions move the fitted head")
        key = (r, self.case.skull_registration)
        if self._poser is None or any(a is not b for a, b in zip(self._poser[0], key, strict=True)):
            warp, linear = fitted_map(r)
            maps = jacobians(warp, linear, r.aligned_template.vertices, r.mesh.faces)
            self._poser = (key, records.head_poser(self.case, r.mesh, maps, records.case_hinge(self.case),
                                                   records.case_globes(self.case)))
        return self._poser[1]


    def set_expression(self, weights: dict[str, float], *, clear_bone: bool = True) -> None:
        """Show the fitted head with the shapes' `weights` ({}: as fitted); the skin is kept out of the bone
        unless `clear_bone` is off (while a slider moves)."""
        self.expression = dict(weights)
        if self.expression and self.case.reconstruction is not None and self.case.registration is None \
                and "register" not in [self.busy, *(n for n, _ in self._queue)]:
            # A case read back from a folder without its registration.npz has its skull but not the registration
            # that finds the condyles and the mandible: made once, off the GUI thread; the head is posed again
            # when it is there.
            self.enqueue("register", steps.register)
        self.posed = (self.poser().pose(self.expression, clear_bone=clear_bone)
                      if self.expression and self.case.reconstruction is not None else None)  # fmt: skip
        self.expressionChanged.emit()

    def _repose(self, *, clear_bone: bool) -> None:
        if self.case.reconstruction is None:
            self.posed = None
        elif self.expression:
            self.posed = self.poser().pose(self.expression, clear_bone=clear_bone)

    def face_parts(self) -> list[tuple[Mesh, np.ndarray]]:
        """The eyes (with their sockets) and the mouth's inside of the head as shown (:func:`.records.head_parts`:
        the sockets follow the lids, the mouth opens with the lips), each (mesh, RGB per vertex); none before a
        fit. The eyes are placed once per fit."""
        r = self.case.reconstruction
        if r is None:
            return []
        if self._look is None or self._look[0] is not r:
            self._look = (r, records.head_look(self.case, with_texture=False))
        return records.head_parts(self._look[1], self.shown_head())

    def shown_head(self) -> np.ndarray | None:
        """The fitted head's vertices as shown: posed with the expression, if one is set."""
        r = self.case.reconstruction
        if r is None:
            return None
        if self.posed is not None and len(self.posed.vertices) == len(r.mesh.vertices):
            return self.posed.vertices
        return r.mesh.vertices


class _LandmarkEdit(QUndoCommand):
    def __init__(self, ctl: CaseController, name: str, old: Landmark, new: Landmark) -> None:
        super().__init__(f"{'move' if new.defined else 'delete'} {name}")
        self.ctl, self.old, self.new = ctl, old, new

    def redo(self) -> None:
        self.ctl._apply_landmark(self.new)

    def undo(self) -> None:
        self.ctl._apply_landmark(self.old)


class _GuideEdit(QUndoCommand):
    def __init__(self, ctl: CaseController, name: str, old, new) -> None:
        super().__init__(f"move guide {name}")
        self.ctl, self.name, self.old, self.new = ctl, name, old, new

    def redo(self) -> None:
        self.ctl._apply_guide(self.name, self.new)

    def undo(self) -> None:
        self.ctl._apply_guide(self.name, self.old)
