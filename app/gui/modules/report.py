"""The report panel: write the evaluation's report.html and report.pdf (the same as `facerecon evaluate`), with
the reconstruction's own files beside them, and say where they are."""

from __future__ import annotations

from PyQt6.QtWidgets import QFileDialog, QLabel, QPushButton, QVBoxLayout, QWidget

from . import Module


class ReportModule(Module):
    name = "report"
    title = "Report"
    order = 40

    def create(self) -> QWidget:
        w = QWidget()
        layout = QVBoxLayout(w)
        note = QLabel("Writes into a folder what <code>facerecon reconstruct</code> and "
                      "<code>facerecon evaluate</code> write: the head (PLY, OBJ), the landmarks (3D Slicer "
                      "markups), reconstruction.json, metrics.json, error_map.ply, distances.csv, report.html "
                      "and report.pdf.")
        note.setWordWrap(True)
        layout.addWidget(note)
        button = QPushButton("Write report…")
        button.clicked.connect(self._write)
        layout.addWidget(button)
        self.where = QLabel("")
        self.where.setWordWrap(True)
        layout.addWidget(self.where)
        layout.addStretch(1)
        self.window.reportWritten.connect(lambda path: self.where.setText(f"wrote {path}"))
        return w

    def _write(self) -> None:
        folder = QFileDialog.getExistingDirectory(self.window, "Write the report into this folder")
        if folder:
            self.window.write_report(folder)
