"""Comparison with the true skin (validation cases, where the face is in the scan): the reconstruction over the
true skin with opacity sliders, the signed error heat map with its colour bar in mm, the region table, builds in
one click, and the report (the same report.html / report.pdf as `facerecon evaluate`)."""

from __future__ import annotations

import numpy as np
from PyQt6.QtCore import Qt
from PyQt6.QtGui import QColor, QImage, QPixmap
from PyQt6.QtWidgets import (
    QCheckBox,
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QPushButton,
    QSlider,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from facerecon.fitting.evaluate import COLOUR_LIMIT_MM, REGIONS, error_colours
from facerecon.session.case import TableChoice

from . import Module


def colour_bar(width: int = 240, height: int = 14) -> QPixmap:
    """The heat map's colour ramp, −limit (too thin, blue) to +limit (too thick, red)."""
    values = np.linspace(-COLOUR_LIMIT_MM, COLOUR_LIMIT_MM, width)
    rgb = np.ascontiguousarray(np.repeat(error_colours(values)[None], height, axis=0))
    return QPixmap.fromImage(QImage(rgb.data, width, height, 3 * width, QImage.Format.Format_RGB888).copy())


class ComparisonModule(Module):
    name = "comparison"
    title = "Comparison"
    order = 30

    def create(self) -> QWidget:
        w = QWidget()
        layout = QVBoxLayout(w)
        form = QFormLayout()
        self.sliders = {}
        for layer, label in (("reconstruction", "reconstruction"), ("skin", "true skin"), ("skull", "skull")):
            row = QHBoxLayout()
            shown = QCheckBox()
            shown.setChecked(self.state.layers[layer][0])
            shown.toggled.connect(lambda on, n=layer: self.state.set_layer(n, shown=on))
            s = QSlider(Qt.Orientation.Horizontal)
            s.setRange(0, 100)
            s.setValue(int(100 * self.state.layers[layer][1]))
            s.valueChanged.connect(lambda v, n=layer: self.state.set_layer(n, opacity=v / 100.0))
            row.addWidget(shown)
            row.addWidget(s)
            form.addRow(label, row)
            self.sliders[layer] = s
        layout.addLayout(form)
        self.heat = QCheckBox("colour the reconstruction by its signed error")
        self.heat.toggled.connect(self.state.set_heat_map)
        layout.addWidget(self.heat)
        bar = QLabel()
        bar.setPixmap(colour_bar())
        layout.addWidget(bar)
        layout.addWidget(QLabel(f"−{COLOUR_LIMIT_MM:g} mm (too thin)   0   +{COLOUR_LIMIT_MM:g} mm (too thick)"))
        row = QHBoxLayout()
        ev = QPushButton("Evaluate")
        ev.clicked.connect(self.ctl.evaluate)
        row.addWidget(ev)
        for build in ("slender", "normal", "obese"):
            b = QPushButton(build)
            b.setToolTip(f"fit with the {build} column and compare")
            b.clicked.connect(lambda _=False, x=build: self.switch_build(x))
            row.addWidget(b)
        layout.addLayout(row)
        self.headline = QLabel("no comparison yet")
        self.headline.setWordWrap(True)
        layout.addWidget(self.headline)
        self.table = QTableWidget(len(REGIONS), 3)
        self.table.setHorizontalHeaderLabels(["region", "within 2.5 mm (%)", "mean signed (mm)"])
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        layout.addWidget(self.table, 1)
        report = QPushButton("Write report…")
        report.clicked.connect(self.write_report)
        layout.addWidget(report)
        self.state.layersChanged.connect(lambda: self.heat.setChecked(self.state.heat_map))
        self.ctl.comparisonChanged.connect(self.show)
        self.ctl.caseOpened.connect(self.show)
        self.show()
        return w

    def switch_build(self, build: str) -> None:
        t = self.ctl.case.table_choice
        self.window.guarded(self.ctl.set_table, TableChoice(t.table, t.sex, build, t.csv, t.exclude, t.allow_fallback))
        self.ctl.evaluate()
        self.heat.setChecked(True)

    def show(self) -> None:
        cmp_ = self.ctl.case.comparison
        if cmp_ is None:
            self.headline.setText("no comparison yet (Evaluate compares the reconstruction with the true skin)")
            self.table.clearContents()
            return
        m = cmp_.evaluation.metrics
        t = self.ctl.case.table_choice
        self.headline.setText(f"<b>{m['within_2_5mm_pct']:.1f} %</b> of the face within 2.5 mm; mean |d| "
                              f"{m['mean_abs_mm']:.2f} mm, mean signed {m['mean_signed_mm']:+.2f} mm "
                              f"({t.table} {t.sex} {t.build})"
                              + ("" if self.ctl.case.is_current("evaluation") else " — <i>predates the last edit</i>"))
        for i, name in enumerate(REGIONS):
            r = m["regions"].get(name, {})
            cells = [name, "–" if not r.get("n") else f"{r['within_2_5mm_pct']:.1f}",
                     "–" if not r.get("n") else f"{r['mean_signed_mm']:+.2f}"]  # fmt: skip
            for j, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if j == 2 and r.get("n") and abs(r["mean_signed_mm"]) > 2.5:
                    item.setBackground(QColor(253, 226, 226))
                self.table.setItem(i, j, item)

    def write_report(self) -> None:
        folder = QFileDialog.getExistingDirectory(self.window, "Write the report into this folder")
        if folder:
            self.window.write_report(folder)
