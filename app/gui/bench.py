"""The workstation's own figures, measured in a real window (run by `facerecon bench` under Xvfb):
``python -m facerecon.gui.bench CT LANDMARKS OUT.json``.

- open → first full render: the window shown, the CT read, the surfaces extracted, the landmarks placed and the
  face fitted, and every view drawn once (the 3D view's frame included);
- slice change: one wheel step in the axial view until its repaint (slice, window/level, three contours,
  landmarks, needles) has ended, p50 and p95;
- crosshair move: a new cursor until the three slice views have repainted (the 3D view draws the cursor at most
  every 120 ms, off this path; its frame time is reported apart);
- landmark release: a landmark moved by 2 mm, the refit, and the slice views' repaint; the 3D frame apart;
- the process's peak memory (max RSS).
"""

from __future__ import annotations

import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def _until(app, predicate, timeout_s: float = 10.0) -> None:
    end = time.perf_counter() + timeout_s
    while not predicate():
        app.processEvents()
        if time.perf_counter() > end:
            raise TimeoutError("the views did not repaint")


def _repainted(app, views, before) -> float:
    """Process events until each view has painted once more than `before`; when the last paint ended."""
    _until(app, lambda: all(v.painted[0] > b for v, b in zip(views, before, strict=True)))
    return max(v.painted[1] for v in views)


def measure(ct: Path, landmarks: Path | None, *, repeat: int = 40) -> dict:
    from PyQt6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication(sys.argv[:1])
    t0 = time.perf_counter()
    from facerecon.gui.window import MainWindow

    w = MainWindow()
    w.resize(1600, 1000)
    w.show()
    w.open(ct, landmarks=landmarks)
    assert w.ctl.wait(600), "the background steps did not finish"
    views = list(w.views.values())
    before = [v.painted[0] for v in views]
    for v in views:
        v.update()
    _repainted(app, views, before)
    w.view3d.render()
    out: dict = {"seconds": {"open_to_first_full_render": time.perf_counter() - t0}}
    out["steps_s"] = {k: round(v, 3) for k, v in w.ctl.last_step_s.items()}
    axial = w.views["axial"]
    vol = w.ctl.case.volume
    out["axial_slice_pixels"] = list(axial.current_slice()[1].values.shape)
    step = float(vol.spacing.min())
    # Slice changes: one wheel step each, up and down through the face.
    slice_s = []
    for k in range(repeat):
        p = w.state.cursor_lps.copy()
        p[2] += step * (1 if (k // 10) % 2 == 0 else -1)
        b = axial.painted[0]
        t = time.perf_counter()
        w.state.set_cursor(p)
        end = _repainted(app, [axial], [b])
        slice_s.append(end - t)
    # Crosshair moves in the axial plane: the other two views change slice.
    cross_s = []
    rng = np.random.default_rng(0)
    centre = w.state.cursor_lps.copy()
    for _ in range(repeat):
        p = centre + np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.0])
        b = [v.painted[0] for v in views]
        t = time.perf_counter()
        w.state.set_cursor(p)
        end = _repainted(app, views, b)
        cross_s.append(end - t)
    # Landmark release: refit and the slice views redrawn.
    release_s, refit_s = [], []
    name = "pog"
    start = w.ctl.case.landmarks[name].point_lps.copy()
    w.state.set_cursor(start)
    app.processEvents()
    for k in range(max(5, repeat // 4)):
        b = [v.painted[0] for v in views]
        t = time.perf_counter()
        w.ctl.move_landmark(name, start + np.array([0.0, -2.0 if k % 2 == 0 else 0.0, 0.0]))
        refit_s.append(w.ctl.last_step_s.get("refit", float("nan")))
        end = _repainted(app, views, b)
        release_s.append(end - t)
    n3d = len(w.view3d.render_s)
    for _ in range(5):
        w.view3d.render()
    frames = w.view3d.render_s[n3d:]

    def p(values, q):
        return round(float(np.percentile(values, q)), 4)

    out["seconds"].update({
        "slice_change_p50": p(slice_s, 50), "slice_change_p95": p(slice_s, 95),
        "crosshair_all_views_p50": p(cross_s, 50), "crosshair_all_views_p95": p(cross_s, 95),
        "landmark_release_refit_and_redraw_p50": p(release_s, 50),
        "landmark_release_refit_and_redraw_p95": p(release_s, 95),
        "refit_p50": p(refit_s, 50), "view3d_frame_median": round(statistics.median(frames), 4),
    })  # fmt: skip
    out["seconds"]["open_to_first_full_render"] = round(out["seconds"]["open_to_first_full_render"], 3)
    out["memory_mb"] = {"gui_peak_rss": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    w.close()
    return out


def main(argv: list[str]) -> int:
    ct, landmarks, target = Path(argv[0]), (Path(argv[1]) if argv[1] != "-" else None), Path(argv[2])
    result = measure(ct, landmarks)
    target.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
