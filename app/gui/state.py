"""The state the linked views share (napari's observable model, Slicer's parameter node): one cursor in LPS mm,
one active landmark, one window/level, which layers are shown. Views subscribe to its signals and never talk to
each other; nothing here holds a widget or a VTK actor."""

from __future__ import annotations

import numpy as np
from PyQt6.QtCore import QObject, pyqtSignal

#: Window/level presets in HU (width, centre), as 3D Slicer and ITK-SNAP offer them.
PRESETS = {"bone": (2000.0, 400.0), "soft tissue": (400.0, 40.0), "skin": (1200.0, -350.0)}

#: The 3D layers and the contours drawn on the slices: (shown, opacity).
LAYERS = {"skull": (True, 1.0), "skin": (True, 0.35), "reconstruction": (True, 1.0), "landmarks": (True, 1.0),
          "needles": (True, 1.0)}  # fmt: skip


class ViewerState(QObject):
    cursorChanged = pyqtSignal()
    windowLevelChanged = pyqtSignal()
    activeLandmarkChanged = pyqtSignal()
    layersChanged = pyqtSignal()
    placingChanged = pyqtSignal()
    centreRequested = pyqtSignal()  # every view: bring the cursor to its middle

    def __init__(self) -> None:
        super().__init__()
        self.cursor_lps = np.zeros(3)
        self.window, self.level = PRESETS["bone"]
        self.active_landmark: str | None = None
        self.placing = False  # the next click in a view places the active landmark
        self.layers = {k: list(v) for k, v in LAYERS.items()}
        self.heat_map = False

    def set_cursor(self, point_lps) -> None:
        p = np.asarray(point_lps, float).reshape(3)
        if not np.array_equal(p, self.cursor_lps):
            self.cursor_lps = p
            self.cursorChanged.emit()

    def set_window_level(self, window: float, level: float) -> None:
        window = max(1.0, float(window))
        if (window, level) != (self.window, self.level):
            self.window, self.level = window, float(level)
            self.windowLevelChanged.emit()

    def centre_on(self, point_lps) -> None:
        """Move the cursor to `point_lps` and have every view centre it (selecting a landmark does this)."""
        self.set_cursor(point_lps)
        self.centreRequested.emit()

    def set_active(self, name: str | None) -> None:
        if name != self.active_landmark:
            self.active_landmark = name
            self.activeLandmarkChanged.emit()

    def set_placing(self, on: bool) -> None:
        if on != self.placing:
            self.placing = on
            self.placingChanged.emit()

    def set_layer(self, name: str, *, shown: bool | None = None, opacity: float | None = None) -> None:
        layer = self.layers[name]
        if shown is not None:
            layer[0] = bool(shown)
        if opacity is not None:
            layer[1] = float(opacity)
        self.layersChanged.emit()

    def set_heat_map(self, on: bool) -> None:
        self.heat_map = bool(on)
        self.layersChanged.emit()
