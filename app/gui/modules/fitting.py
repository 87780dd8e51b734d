"""The fitting panel: table, sex, build, a custom CSV and exclusions; the fit is redone when they change, and
refitted live (the moved landmark's target, the hints, the last warp) whenever a landmark or guide is released."""

from __future__ import annotations

from pathlib import Path

from PyQt6.QtCore import Qt
from PyQt6.QtWidgets import (
    QComboBox,
    QFileDialog,
    QFormLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from facerecon.fitting.landmarks import load_catalogue
from facerecon.fitting.tables import SHIPPED, TableError
from facerecon.session.case import TableChoice

from . import Module

CUSTOM = "your own CSV…"
FACE_MODEL_LABELS = {"ict": "ICT identity modes", "none": "none (the template's shape)"}


class FittingModule(Module):
    name = "fitting"
    title = "Fitting"
    order = 20

    def create(self) -> QWidget:
        w = QWidget()
        layout = QVBoxLayout(w)
        form = QFormLayout()
        self.table = QComboBox()
        self.table.addItems([*SHIPPED, CUSTOM])
        self.sex = QComboBox()
        self.sex.addItems(["F", "M"])
        self.build = QComboBox()
        self.build.addItems(["slender", "normal", "obese"])
        self.face_model = QComboBox()
        for key, label in FACE_MODEL_LABELS.items():
            self.face_model.addItem(label, key)
        self.face_model.setToolTip("a statistical face prior (the template's 100 identity modes, regularised by "
                                   "the evidence) fitted to the depth markers before the warp, or none")
        form.addRow("table", self.table)
        form.addRow("sex", self.sex)
        form.addRow("build", self.build)
        form.addRow("face model", self.face_model)
        layout.addLayout(form)
        layout.addWidget(QLabel("leave out (tissue depths that mean little here):"))
        self.exclude = QListWidget()
        bases = sorted({e.base for e in load_catalogue().values() if e.kind == "skull_skin"})
        for b in bases:
            item = QListWidgetItem(b)
            item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
            item.setCheckState(Qt.CheckState.Unchecked)
            self.exclude.addItem(item)
        layout.addWidget(self.exclude, 1)
        fit = QPushButton("Fit again")
        fit.clicked.connect(self.ctl.fit)
        layout.addWidget(fit)
        self.info = QLabel()
        self.info.setWordWrap(True)
        layout.addWidget(self.info)
        self._csv: Path | None = None
        self._loading = False
        self.show_choice()
        for combo in (self.table, self.sex, self.build):
            combo.currentTextChanged.connect(self.apply)
        self.face_model.currentIndexChanged.connect(self.apply_face_model)
        self.exclude.itemChanged.connect(self.apply)
        self.ctl.caseOpened.connect(self.show_choice)
        self.ctl.reconstructionChanged.connect(self.show_fit)
        return w

    def show_choice(self) -> None:
        self._loading = True
        t = self.ctl.case.table_choice
        self.table.setCurrentText(CUSTOM if t.csv is not None else t.table)
        self.sex.setCurrentText(t.sex)
        self.build.setCurrentText(t.build)
        self.face_model.setCurrentIndex(max(0, self.face_model.findData(self.ctl.case.fit_choice.face_model)))
        self._csv = t.csv
        for i in range(self.exclude.count()):
            item = self.exclude.item(i)
            item.setCheckState(Qt.CheckState.Checked if item.text() in t.exclude else Qt.CheckState.Unchecked)
        self._loading = False
        self.show_pooled()
        self.show_fit()

    def show_pooled(self) -> None:
        """Sex and build greyed out for a table with one depth per landmark (the 2023 T-Table, a user's own)."""
        try:
            pooled = self.ctl.case.table.single_column
        except TableError:  # an unreadable user table says so when the fit runs
            pooled = False
        why = "this table has one depth per landmark: sex and build do not apply" if pooled else ""
        for combo in (self.sex, self.build):
            combo.setEnabled(not pooled)
            combo.setToolTip(why)

    def choice(self) -> TableChoice:
        excluded = tuple(self.exclude.item(i).text() for i in range(self.exclude.count())
                         if self.exclude.item(i).checkState() == Qt.CheckState.Checked)  # fmt: skip
        table = self.table.currentText()
        return TableChoice(table="rhine1984" if table == CUSTOM else table, sex=self.sex.currentText(),
                           build=self.build.currentText(), csv=self._csv if table == CUSTOM else None,
                           exclude=excluded)  # fmt: skip

    def apply(self, *_) -> None:
        if self._loading:
            return
        if self.table.currentText() == CUSTOM and self._csv is None:
            path, _ = QFileDialog.getOpenFileName(self.window, "Tissue-depth table", "", "CSV (*.csv)")
            if not path:
                self.show_choice()
                return
            self._csv = Path(path)
        self.window.guarded(self.ctl.set_table, self.choice())
        self.show_pooled()

    def apply_face_model(self, *_) -> None:
        if not self._loading:
            self.window.guarded(self.ctl.set_face_model, self.face_model.currentData())

    def show_fit(self) -> None:
        case = self.ctl.case
        r, v = case.reconstruction, case.versus_true_skin
        if r is None:
            self.info.setText("no reconstruction yet: place the landmarks (or press Automatic)")
            return
        refit = self.ctl.last_step_s.get("refit")
        self.info.setText(
            f"{len(r.skull_landmarks)} landmarks + {r.extra.get('count', 0)} extra; "
            + ("face model: noise " + ", ".join(f"{k} {v} mm" for k, v in r.face_model["sigma_mm"].items())
               + f", |w| {r.face_model['weights_norm']}; "
               if r.face_model.get("model") != "none" else "")
            + (f"versus the true skin: {v['within_2_5mm_pct']} % of the face within 2.5 mm, mean |d| "
               f"{v['mean_abs_mm']} mm" if v else "")
            + (f"<br>last refit {1000 * refit:.0f} ms" if refit else "")
            + ("<br><i>the fit predates the last edit</i>" if not case.is_current("reconstruction") else ""))
