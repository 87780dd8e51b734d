"""The workstation: linked slice and 3D views for landmarking, live fitting and comparison, on the session layer
(:mod:`facerecon.session`): every click ends in the same steps the command line runs.

Start it with ``facerecon gui [INPUT | CASE_DIR]``. It needs a display (X11; ``xvfb-run`` on a headless machine):
pyvistaqt's 3D view renders only there.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def run(input_path: Path | None = None, *, landmarks: Path | None = None, case_dir: Path | None = None,
        screenshot: Path | None = None, timeout_s: float = 300.0) -> int:  # fmt: skip
    """Open the window (on `input_path`, a CT or a case folder, if given) and run until it is closed; with
    `screenshot`, wait for the background steps, write a PNG of the whole window and exit."""
    os.environ.setdefault("QT_API", "pyqt6")
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        from facerecon.session import FaceReconError

        raise FaceReconError("the workstation needs a display; on a machine without one run it under xvfb-run "
                             "(e.g. xvfb-run -a -s '-screen 0 1600x1000x24' facerecon gui ...)")  # fmt: skip
    import gc

    from PyQt6.QtWidgets import QApplication

    from .collector import GarbageCollector
    from .window import MainWindow

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("facerecon")
    collector = GarbageCollector(parent=app)  # noqa: F841 - kept by its parent; collects on the GUI thread only
    window = MainWindow()
    window.show()
    if input_path is not None:
        window.open(input_path, case_dir=case_dir, landmarks=landmarks)
    gc.freeze()  # the objects made at start-up are never collected: no pauses from scanning them (stack notes)
    if screenshot is not None:
        window.ctl.wait(timeout_s)
        app.processEvents()
        window.screenshot(screenshot)
        window.close()
        return 1 if any(not d.startswith("module ") and m for m, d in window.errors) and not Path(screenshot).exists() \
            else 0
    return app.exec()
