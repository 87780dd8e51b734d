"""Python's cyclic garbage collected on the GUI thread, between events.

Left to itself the collector runs wherever an allocation happens to cross its threshold: inside a widget's paint,
or in a worker thread of the controller. Freeing a window's Qt or VTK objects there (a closed window caught in a
reference cycle) can crash the process — seen once in the test suite as a segmentation fault during a slice view's
paint. So automatic collection is switched off and a timer collects on the GUI thread, by the same generation
thresholds Python itself uses (as pyqtgraph's GarbageCollector does).
"""

from __future__ import annotations

import gc

from PyQt6.QtCore import QObject, QTimer


class GarbageCollector(QObject):
    def __init__(self, interval_ms: int = 1000, parent: QObject | None = None):
        super().__init__(parent)
        self.threshold = gc.get_threshold()
        gc.disable()
        self.timer = QTimer(self)
        self.timer.timeout.connect(self.check)
        self.timer.start(interval_ms)

    def check(self) -> None:
        """Collect the generations whose counts passed their thresholds (youngest first)."""
        c0, c1, c2 = gc.get_count()
        if c0 > self.threshold[0]:
            gc.collect(0)
            if c1 > self.threshold[1]:
                gc.collect(1)
                if c2 > self.threshold[2]:
                    gc.collect(2)

    def stop(self) -> None:
        self.timer.stop()
        gc.enable()
