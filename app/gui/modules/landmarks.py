"""The landmark palette: the whole catalogue grouped (midline, bilateral, skin-only), each with its status and
confidence colour, the next pending one highlighted, the low-confidence automatic ones listed for review; place,
delete, automatic placement, import and export (3D Slicer .mrk.json and .fcsv)."""

from __future__ import annotations

from PyQt6.QtCore import Qt
from PyQt6.QtGui import QBrush, QColor, QFont, QKeySequence, QShortcut
from PyQt6.QtWidgets import (
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QTreeWidget,
    QTreeWidgetItem,
    QVBoxLayout,
    QWidget,
)

from facerecon.fitting.autolandmarks import LOW_CONFIDENCE
from facerecon.fitting.landmarks import load_catalogue
from facerecon.session.case import catalogue_groups

from ..slice_view import confidence_colour
from . import Module


class LandmarksModule(Module):
    name = "landmarks"
    title = "Landmarks"
    order = 10

    def create(self) -> QWidget:
        w = QWidget()
        layout = QVBoxLayout(w)
        self.review = QLabel()
        self.review.setWordWrap(True)
        layout.addWidget(self.review)
        self.tree = QTreeWidget()
        self.tree.setHeaderLabels(["landmark", "status", "confidence"])
        self.tree.setColumnWidth(0, 120)
        self.tree.setColumnWidth(1, 160)  # "automatic (low, check); not fitted"
        self.tree.itemSelectionChanged.connect(self._selected)
        layout.addWidget(self.tree, 1)
        row = QHBoxLayout()
        self.place = QPushButton("Place (P)")
        self.place.setCheckable(True)
        self.place.toggled.connect(self.state.set_placing)
        self.delete = QPushButton("Delete")
        self.delete.clicked.connect(self._delete)
        self.auto = QPushButton("Automatic")
        self.auto.setToolTip("place every landmark automatically (reference-skull registration and rules); "
                             "landmarks you placed stay")  # fmt: skip
        self.auto.clicked.connect(self.ctl.detect)
        for b in (self.place, self.delete, self.auto):
            row.addWidget(b)
        layout.addLayout(row)
        row = QHBoxLayout()
        imp, exp = QPushButton("Import…"), QPushButton("Export…")
        imp.clicked.connect(self._import)
        exp.clicked.connect(self._export)
        row.addWidget(imp)
        row.addWidget(exp)
        layout.addLayout(row)
        QShortcut(QKeySequence("P"), self.window, activated=self.place.toggle)
        QShortcut(QKeySequence(Qt.Key.Key_Delete), self.window, activated=self._delete)
        self.items: dict[str, QTreeWidgetItem] = {}
        self._build()
        self.ctl.landmarksChanged.connect(self.refresh)
        self.ctl.reconstructionChanged.connect(self.refresh)
        self.ctl.caseOpened.connect(self.refresh)
        self.state.activeLandmarkChanged.connect(self._show_active)
        self.state.placingChanged.connect(lambda: self.place.setChecked(self.state.placing))
        self.refresh()
        return w

    def _build(self) -> None:
        catalogue = load_catalogue()
        for group, names in catalogue_groups().items():
            top = QTreeWidgetItem([f"{group} ({len(names)})"])
            top.setFlags(top.flags() & ~Qt.ItemFlag.ItemIsSelectable)
            self.tree.addTopLevelItem(top)
            for n in names:
                item = QTreeWidgetItem([n, "", ""])
                item.setToolTip(0, f"{catalogue[n].name}: {catalogue[n].definition}")
                item.setData(0, Qt.ItemDataRole.UserRole, n)
                if group == "skin-only":
                    item.setFlags(item.flags() & ~Qt.ItemFlag.ItemIsSelectable)
                top.addChild(item)
                self.items[n] = item
            top.setExpanded(True)

    def next_pending(self) -> str | None:
        pending = self.ctl.case.pending_landmarks()
        return pending[0] if pending else None

    def refresh(self) -> None:
        case = self.ctl.case
        nxt = self.next_pending()
        skin = case.reconstruction.skin_targets if case.reconstruction is not None else None
        # Placed, but the fit left them out: their skin targets lay inside the skull (the depth ray ran into a cavity).
        unfitted = (case.reconstruction.extra.get("targets_inside_skull_mm") or {}) if case.reconstruction else {}
        for name, item in self.items.items():
            lm = case.landmarks.get(name)
            if lm is None:  # skin-only: derived by the hints from the skull
                item.setText(1, "from hints" if skin is not None and name in skin else "—")
                item.setText(2, "")
                continue
            item.setText(1, lm.status + (" (low, check)" if lm.low_confidence else "")
                         + ("; not fitted" if name in unfitted else ""))  # fmt: skip
            item.setText(2, "" if lm.confidence is None or lm.status != "automatic" else f"{lm.confidence:.2f}")
            item.setForeground(1, QBrush(confidence_colour(lm)) if lm.defined else QBrush(QColor(140, 140, 140)))
            font = QFont()
            font.setBold(name == nxt)
            item.setFont(0, font)
            item.setToolTip(1, (lm.reason or lm.status) + (
                f"\nnot used by the fit: its skin target lay {unfitted[name]:g} mm inside the skull's hull (the depth "
                "ray runs into a cavity): move it, or give its depth direction (reconstruct --direction)"
                if name in unfitted else ""))
        low = case.low_confidence_landmarks()
        undefined = [n for n, lm in case.landmarks.items() if lm.status == "undefined"]
        self.review.setText(
            f"<b>{len(case.defined_landmarks())}</b> of {len(case.landmarks)} placed; "
            f"next pending: <b>{nxt or 'none'}</b><br>"
            f"check (confidence &lt; {LOW_CONFIDENCE:g}): {', '.join(low) or 'none'}<br>"
            f"undefined (not in the scan): {', '.join(undefined) or 'none'}"
            + (f"<br>not used by the fit (target inside the skull): {', '.join(unfitted)}" if unfitted else ""))
        if self.state.placing and self.state.active_landmark and case.landmarks[self.state.active_landmark].defined \
                and nxt is not None and self.ctl.case.landmarks[self.state.active_landmark].status == "placed":
            self.state.set_active(nxt)  # placing walks through the pending landmarks

    def _selected(self) -> None:
        items = self.tree.selectedItems()
        if not items:
            return
        name = items[0].data(0, Qt.ItemDataRole.UserRole)
        if not name:
            return
        self.state.set_active(name)
        lm = self.ctl.case.landmarks.get(name)
        if lm is not None and lm.point_lps is not None:
            self.state.centre_on(lm.point_lps)  # selecting a landmark centres all views on it

    def _show_active(self) -> None:
        name = self.state.active_landmark
        item = self.items.get(name) if name else None
        if item is not None and not item.isSelected():
            # Made active elsewhere (a click on it in a view): show it, without centring the views on it.
            self.tree.blockSignals(True)
            self.tree.setCurrentItem(item)
            self.tree.blockSignals(False)

    def _delete(self) -> None:
        name = self.state.active_landmark
        if name and name in self.ctl.case.landmarks:
            self.ctl.clear_landmark(name)

    def _import(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self.window, "Import skull landmarks or guides", "",
                                              "3D Slicer markups, guides (*.mrk.json *.json *.fcsv)")  # fmt: skip
        if path:
            self.window.guarded(self.ctl.import_landmarks, path)

    def _export(self) -> None:
        kinds = "3D Slicer markups (*.mrk.json);;3D Slicer fiducials (*.fcsv)"
        path, _ = QFileDialog.getSaveFileName(self.window, "Export skull landmarks", "skull_landmarks.mrk.json", kinds)
        if path:
            self.window.guarded(self.ctl.export_landmarks, path)
