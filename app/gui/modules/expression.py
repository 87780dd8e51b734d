"""The expression panel: the fitted head smiles, frowns or opens its jaw in the 3D view. A preset sets the action
units' sliders; each slider is one FACS action unit's weight (0 to the capture's full extent). While a slider moves
the head follows at once; when it is released the skin is kept out of the bone (0.4-1.1 s on the sample). The posed head
can be saved as a PLY in the reconstruction's vertex order."""

from __future__ import annotations

from pathlib import Path

from PyQt6.QtCore import Qt
from PyQt6.QtWidgets import (
    QComboBox,
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QScrollArea,
    QSlider,
    QVBoxLayout,
    QWidget,
)

from facerecon.fitting.expressions import PRESETS, shipped_expressions
from facerecon.volume.mesh import Mesh, write_ply

from . import Module

STEPS = 100  # a slider's positions from 0 to weight 1
CUSTOM = "custom"  # what the preset box says once a slider is moved by hand


def _au_key(au: str) -> tuple[int, str]:
    digits = "".join(c for c in au if c.isdigit())
    return int(digits or 0), au


class ExpressionModule(Module):
    name = "expression"
    title = "Expression"
    order = 25

    def create(self) -> QWidget:
        w = self.widget = QWidget()
        layout = QVBoxLayout(w)
        top = QFormLayout()
        self.preset = QComboBox()
        self.preset.addItems([*PRESETS, CUSTOM])
        self.preset.setToolTip("a preset sets the action units below (FACS: smile = AU6 + AU12, ...)")
        top.addRow("preset", self.preset)
        layout.addLayout(top)
        self.ex = shipped_expressions(len(self.ctl.case.template.mesh.vertices))
        units = sorted(self.ex.facs, key=_au_key)
        names = self.ex.info.get("facs", {})
        sliders = QWidget()
        form = QFormLayout(sliders)
        self.sliders: dict[str, QSlider] = {}
        for au in units:
            s = QSlider(Qt.Orientation.Horizontal)
            s.setRange(0, STEPS)
            s.setObjectName(f"au_{au}")
            s.setToolTip(f"{au} {names.get(au, {}).get('name', '')}: " + ", ".join(self.ex.facs[au]))
            s.valueChanged.connect(self.moved)
            s.sliderReleased.connect(self.released)
            form.addRow(f"{au} {names.get(au, {}).get('name', '')}", s)
            self.sliders[au] = s
        scroll = QScrollArea()
        scroll.setWidget(sliders)
        scroll.setWidgetResizable(True)
        layout.addWidget(scroll, 1)
        row = QHBoxLayout()
        reset = QPushButton("Neutral")
        reset.clicked.connect(lambda: self.preset.setCurrentText("neutral"))
        save = QPushButton("Save as PLY…")
        save.clicked.connect(self.save)
        row.addWidget(reset)
        row.addWidget(save)
        layout.addLayout(row)
        self.info = QLabel()
        self.info.setWordWrap(True)
        layout.addWidget(self.info)
        self._setting = False
        self.preset.currentTextChanged.connect(self.choose)
        self.ctl.expressionChanged.connect(self.show_info)
        self.ctl.reconstructionChanged.connect(self.show_info)
        self.show_info()
        return w

    def weights(self) -> dict[str, float]:
        """The shapes' weights the sliders give."""
        return self.ex.shape_weights(au={au: s.value() / STEPS for au, s in self.sliders.items() if s.value()})

    def choose(self, preset: str) -> None:
        if preset == CUSTOM:
            return
        self._setting = True
        units = PRESETS.get(preset, {})
        for au, s in self.sliders.items():
            s.setValue(round(STEPS * min(1.0, units.get(au, 0.0))))
        self._setting = False
        self.apply(clear_bone=True)

    def moved(self, *_) -> None:
        if not self._setting:
            self.preset.blockSignals(True)
            self.preset.setCurrentText(CUSTOM)
            self.preset.blockSignals(False)
            # A drag (or the keyboard) moves the head at once; the bone guard waits for the release.
            self.apply(clear_bone=not any(s.isSliderDown() for s in self.sliders.values()))

    def released(self) -> None:
        self.apply(clear_bone=True)

    def apply(self, *, clear_bone: bool) -> None:
        if self.ctl.case.reconstruction is None:
            self.show_info()
            return
        self.window.guarded(self.ctl.set_expression, self.weights(), clear_bone=clear_bone)

    def show_info(self) -> None:
        posed, r = self.ctl.posed, self.ctl.case.reconstruction
        if r is None:
            self.info.setText("no reconstruction yet: the expressions move the fitted head")
            return
        if posed is None:
            self.info.setText("the fitted head as it is (neutral)")
            return
        lines = []
        jaw = posed.info.get("jaw")
        if jaw and "angle_deg" in jaw:
            lines.append(f"jaw opened {abs(jaw['angle_deg']):.1f}° about this skull's condyles")
        elif jaw:
            lines.append("jaw: the template's own motion (no condyles found)")
        bone = posed.info.get("bone")
        if bone is None:
            lines.append("<i>skin in the bone not checked yet (release the slider)</i>")
        else:
            lines.append(f"{bone['vertices_pushed']} skin vertices kept {bone['clearance_mm']} mm out of the bone; "
                         f"{bone['vertices_inside_bone']} left inside"
                         + (f" (deepest {bone['max_depth_inside_bone_mm']} mm)" if bone["vertices_inside_bone"]
                            else ""))  # fmt: skip
        self.info.setText("<br>".join(lines))

    def save(self) -> None:
        if self.ctl.case.reconstruction is None:
            self.window.show_error("nothing to save: no reconstruction yet", "")
            return
        path, _ = QFileDialog.getSaveFileName(self.window, "Save the posed head", "reconstruction_expression.ply",
                                              "PLY (*.ply)")  # fmt: skip
        if path:
            self.window.guarded(self.write, Path(path))

    def write(self, path: Path) -> None:
        """The head as shown (posed, or as fitted) to `path`, with the weights and the template in its header."""
        vertices = self.ctl.shown_head()
        spec = ", ".join(f"{s}={w:g}" for s, w in self.ctl.expression.items()) or "none"
        template = self.ctl.case.template
        write_ply(Mesh(vertices, self.ctl.case.reconstruction.mesh.faces), path,
                  comments=[f"facerecon workstation: the fitted head of {self.ctl.case.title}",
                            f"expression: {spec}", f"expressions {self.ex.version}",
                            f"template {template.info.get('version')}"],
                  vertex_scalars={"region": template.region.astype("float32")})  # fmt: skip
        self.ctl.message.emit(f"wrote {path}")
