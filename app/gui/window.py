"""The workstation's main window: four linked views in the radiological layout (axial, 3D / sagittal, coronal, as
3D Slicer's four-up), the tool panels found as modules, menus, the status bar with the position and HU under the
mouse, progress and Cancel, and error dialogs with the one-line message and the details."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PyQt6.QtCore import QSettings, Qt, pyqtSignal
from PyQt6.QtGui import QAction, QKeySequence
from PyQt6.QtWidgets import (
    QApplication,
    QDockWidget,
    QFileDialog,
    QLabel,
    QMainWindow,
    QMessageBox,
    QProgressBar,
    QPushButton,
    QSplitter,
    QTabWidget,
    QWidget,
)

from facerecon.session import FaceReconError

from .controller import CaseController
from .modules import discover
from .slice_view import SliceView
from .state import PRESETS, ViewerState
from .view3d import View3D

TITLE = "facerecon"


class MainWindow(QMainWindow):
    reportWritten = pyqtSignal(str)

    def __init__(self) -> None:
        super().__init__()
        self.state = ViewerState()
        self.ctl = CaseController()
        self.setWindowTitle(TITLE)
        self.resize(1600, 1000)
        self.views = {name: SliceView(name, self.state, self.ctl) for name in ("axial", "sagittal", "coronal")}
        self.view3d = View3D(self.state, self.ctl)
        top, bottom = QSplitter(Qt.Orientation.Horizontal), QSplitter(Qt.Orientation.Horizontal)
        top.addWidget(self.views["axial"])
        top.addWidget(self.view3d)
        bottom.addWidget(self.views["sagittal"])
        bottom.addWidget(self.views["coronal"])
        self.grid = QSplitter(Qt.Orientation.Vertical)
        self.grid.addWidget(top)
        self.grid.addWidget(bottom)
        self.setCentralWidget(self.grid)
        for split in (top, bottom, self.grid):
            split.setSizes([1000, 1000])  # four equal views to start with
        self.panes: list[QWidget] = [self.views["axial"], self.view3d, self.views["sagittal"], self.views["coronal"]]
        for pane in self.panes:
            pane.maximizeRequested.connect(lambda p=pane: self.toggle_maximised(p))
        for v in self.views.values():
            v.hovered.connect(self._hover)
        self._build_status()
        self._build_modules()
        self._build_menus()
        self.ctl.failed.connect(self.show_error)
        self.ctl.message.connect(lambda m: self.statusBar().showMessage(m, 8000))
        self.ctl.progress.connect(self._progress)
        self.ctl.busyChanged.connect(self._busy)
        self.ctl.caseOpened.connect(self._opened)
        self.ctl.surfacesChanged.connect(self._centre_cursor)
        self.ctl.saved.connect(self._saved)
        self.errors: list[tuple[str, str]] = []
        self._maximised: QWidget | None = None

    def _saved(self, folder: str) -> None:
        """The autosave's notice, unless a message is showing (what a step left out, an error): it would hide it."""
        bar = self.statusBar()
        if not bar.currentMessage() or bar.currentMessage().startswith("saved "):
            bar.showMessage(f"saved {folder}", 3000)

    # --- building ---------------------------------------------------------------------------------------------
    def _build_status(self) -> None:
        bar = self.statusBar()
        self.position = QLabel("")
        self.position.setMinimumWidth(360)
        bar.addPermanentWidget(self.position)
        self.progress_bar = QProgressBar()
        self.progress_bar.setRange(0, 1000)
        self.progress_bar.setMaximumWidth(260)
        self.progress_bar.setTextVisible(True)
        bar.addPermanentWidget(self.progress_bar)
        self.cancel = QPushButton("Cancel")
        self.cancel.setEnabled(False)
        self.cancel.clicked.connect(self.ctl.cancel)
        bar.addPermanentWidget(self.cancel)

    def _build_modules(self) -> None:
        self.tabs = QTabWidget()
        self.modules = {}
        classes, problems = discover()
        for cls in classes:
            module = cls(self)
            self.tabs.addTab(module.create(), module.title)
            self.modules[module.name] = module
        dock = QDockWidget("Tools", self)
        dock.setObjectName("tools")
        dock.setWidget(self.tabs)
        features = QDockWidget.DockWidgetFeature
        dock.setFeatures(features.DockWidgetMovable | features.DockWidgetFloatable)
        dock.setMinimumWidth(380)
        self.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, dock)
        for p in problems:
            self.errors.append((p, ""))
            self.statusBar().showMessage(p, 10000)

    def _build_menus(self) -> None:
        file = self.menuBar().addMenu("&File")
        for label, slot in (("Open DICOM folder…", self._open_dicom), ("Open volume file…", self._open_volume),
                            ("Open case folder…", self._open_case)):  # fmt: skip
            file.addAction(label, slot)
        self.recent = file.addMenu("Recent cases")
        self._fill_recent()
        file.addSeparator()
        file.addAction("Save case as…", self._save_as)
        file.addAction("Write report…", lambda: self.modules["comparison"].write_report()
                       if "comparison" in self.modules else None)  # fmt: skip
        file.addSeparator()
        quit_ = QAction("Quit", self)
        quit_.setShortcut(QKeySequence("Ctrl+Q"))
        quit_.triggered.connect(self.close)
        file.addAction(quit_)
        self.addAction(quit_)
        edit = self.menuBar().addMenu("&Edit")
        undo = self.ctl.undo.createUndoAction(self, "Undo")
        undo.setShortcut(QKeySequence("Ctrl+Z"))
        redo = self.ctl.undo.createRedoAction(self, "Redo")
        redo.setShortcut(QKeySequence("Ctrl+Shift+Z"))
        edit.addAction(undo)
        edit.addAction(redo)
        self.addAction(undo)
        self.addAction(redo)
        view = self.menuBar().addMenu("&View")
        for name, (w, l_) in PRESETS.items():
            view.addAction(f"Window/level: {name} ({w:g}/{l_:g})",
                           lambda w=w, l_=l_: self.state.set_window_level(w, l_))
        view.addSeparator()
        for layer in self.state.layers:
            action = view.addAction(f"Show {layer}")
            action.setCheckable(True)
            action.setChecked(self.state.layers[layer][0])
            action.toggled.connect(lambda on, n=layer: self.state.set_layer(n, shown=on))
        view.addSeparator()
        view.addAction("3D: front of the head", self.view3d.front)
        view.addAction("Four views", lambda: self.toggle_maximised(None))

    def _fill_recent(self) -> None:
        self.recent.clear()
        for path in QSettings("facerecon", "facerecon").value("recent", [], type=list)[:8]:
            self.recent.addAction(path, lambda p=path: self.open(p))

    # --- opening --------------------------------------------------------------------------------------------
    def open(self, path: str | Path, *, case_dir: str | Path | None = None,
             landmarks: str | Path | None = None) -> None:  # fmt: skip
        self.guarded(self.ctl.open, path, case_dir=case_dir, landmarks=landmarks)
        if self.ctl.case_dir is not None:
            settings = QSettings("facerecon", "facerecon")
            recent = [str(self.ctl.case_dir)] + [p for p in settings.value("recent", [], type=list)
                                                 if p != str(self.ctl.case_dir)]  # fmt: skip
            settings.setValue("recent", recent[:8])
            self._fill_recent()

    def _open_dicom(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Open a DICOM folder")
        if path:
            self.open(path)

    def _open_volume(self) -> None:
        kinds = "CT volumes (*.mha *.mhd *.nrrd *.nhdr *.nii *.nii.gz *.dcm)"
        path, _ = QFileDialog.getOpenFileName(self, "Open a volume", "", kinds)
        if path:
            self.open(path)

    def _open_case(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Open a case folder")
        if path:
            self.open(path)

    def _save_as(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Save the case into this folder (autosaved from now on)")
        if path:
            self.ctl.case_dir = Path(path)
            self.guarded(self.ctl.save_now)

    def _opened(self) -> None:
        c = self.ctl.case
        self.setWindowTitle(f"{TITLE} — {c.title}" + (f" — {self.ctl.case_dir}" if self.ctl.case_dir else ""))
        self._centre_cursor()

    def _centre_cursor(self) -> None:
        c = self.ctl.case
        if c.volume is not None:
            lo, hi = c.volume.bounds_lps()
            self.state.set_cursor(0.5 * (lo + hi))
        elif c.surfaces is not None and len(c.surfaces.skull.vertices):
            self.state.set_cursor(c.surfaces.skull.vertices.mean(0))

    # --- feedback -------------------------------------------------------------------------------------------
    def guarded(self, fn, *args, **kwargs):
        """Call `fn`; a user error becomes the dialog (never a traceback in the user's face)."""
        try:
            return fn(*args, **kwargs)
        except FaceReconError as exc:
            import traceback

            self.show_error(str(exc).splitlines()[0], traceback.format_exc())
        except OSError as exc:
            self.show_error(f"{exc.filename or ''}: {exc.strerror or exc}", "")
        return None

    def show_error(self, message: str, details: str) -> None:
        self.errors.append((message, details))
        box = QMessageBox(QMessageBox.Icon.Warning, TITLE, message, QMessageBox.StandardButton.Ok, self)
        if details:
            box.setDetailedText(details)
        box.setModal(False)
        box.open()

    def _progress(self, fraction: float, message: str) -> None:
        self.progress_bar.setValue(int(1000 * fraction))
        self.progress_bar.setFormat(message[:60])

    def _busy(self, busy: bool) -> None:
        self.cancel.setEnabled(busy)
        if busy:
            QApplication.setOverrideCursor(Qt.CursorShape.BusyCursor)
        else:
            QApplication.restoreOverrideCursor()

    def _hover(self, point) -> None:
        if point is None:
            self.position.setText("")
            return
        hu = self.views["axial"].hu_at(point)
        self.position.setText(f"L {point[0]:+.1f}  P {point[1]:+.1f}  S {point[2]:+.1f} mm"
                              + ("" if hu is None else f"   {hu:.0f} HU"))  # fmt: skip

    def toggle_maximised(self, pane: QWidget | None) -> None:
        """Show `pane` alone (a double click), or all four again (another double click)."""
        if pane is None or self._maximised is pane:
            for p in self.panes:
                p.show()
            for i in range(self.grid.count()):
                self.grid.widget(i).show()
            self._maximised = None
            return
        for p in self.panes:
            p.setVisible(p is pane)
        for i in range(self.grid.count()):
            row = self.grid.widget(i)
            row.setVisible(row.indexOf(pane) >= 0)
        self._maximised = pane

    def write_report(self, folder: str | Path) -> None:
        from facerecon import jobs

        self.statusBar().showMessage("writing the report…")
        QApplication.setOverrideCursor(Qt.CursorShape.WaitCursor)
        try:
            result = self.guarded(jobs.write_case_report, self.ctl.case, Path(folder))
        finally:
            QApplication.restoreOverrideCursor()
        if result is not None:
            _, report = result
            if report.pdf_problem:
                self.show_error(report.pdf_problem, "")
            self.ctl.comparisonChanged.emit()
            self.reportWritten.emit(str(report.html))

    # --- screenshots ----------------------------------------------------------------------------------------
    def screenshot(self, path: str | Path) -> Path:
        """The whole window as a PNG (the 3D view through VTK, whose GL frame a widget grab does not see)."""
        from PyQt6.QtGui import QImage, QPainter

        from facerecon.render import png_bytes
        from facerecon.volume.files import atomic_write_bytes

        QApplication.processEvents()
        self.view3d.render()
        image = self.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
        if self.view3d.isVisible():
            shot = np.ascontiguousarray(self.view3d.plotter.screenshot(return_img=True)[:, :, :3])
            h, w = shot.shape[:2]
            frame = QImage(shot.data, w, h, 3 * w, QImage.Format.Format_RGB888)
            painter = QPainter(image)
            origin = self.view3d.plotter.interactor.mapTo(self, self.view3d.plotter.interactor.rect().topLeft())
            painter.drawImage(origin, frame.scaled(self.view3d.plotter.interactor.size()))
            painter.end()
        w, h = image.width(), image.height()
        ptr = image.constBits()
        ptr.setsize(image.sizeInBytes())
        rows = np.frombuffer(ptr, np.uint8).reshape(h, image.bytesPerLine())[:, : 3 * w].reshape(h, w, 3)
        path = Path(path)
        atomic_write_bytes(path, [png_bytes(rows, {"Software": "facerecon gui", "Source": self.ctl.case.title})])
        return path

    def closeEvent(self, event) -> None:  # noqa: N802
        self.ctl.cancel()
        self.ctl.save_now()
        self.view3d.close()
        super().closeEvent(event)

