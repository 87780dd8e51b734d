"""The workstation under Xvfb (pytest-xvfb), driven as a user would: real mouse and key events on the widgets,
then the case checked; the case driven, then the widgets checked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PyQt6.QtCore import QPoint, QPointF, Qt, QTimer
from PyQt6.QtGui import QWheelEvent
from PyQt6.QtWidgets import QApplication, QMessageBox, QPushButton

from facerecon.resources import resource_path
from facerecon.session import load_case, save_case

SAMPLE = resource_path("samples", "vhf")
CT = SAMPLE / "vhf_head_1mm.mha"
LANDMARKS = SAMPLE / "skull_landmarks.mrk.json"


@pytest.fixture(scope="module")
def window(qapp, tmp_path_factory):
    """The window on the sample with its reference landmarks, the case kept (autosaved) in a folder."""
    from facerecon.gui.window import MainWindow

    case_dir = tmp_path_factory.mktemp("gui") / "case"
    w = MainWindow()
    w.resize(1400, 900)
    w.show()
    w.open(CT, case_dir=case_dir, landmarks=LANDMARKS)
    assert w.ctl.wait(180), "the background steps did not finish"
    assert w.errors == [], w.errors
    yield w
    w.close()


def test_the_window_shows_the_case(window):
    assert "facerecon" in window.windowTitle() and "vhf_head_1mm.mha" in window.windowTitle()
    case = window.ctl.case
    assert case.surfaces is not None and case.reconstruction is not None
    assert set(window.modules) >= {"landmarks", "fitting", "comparison", "report"}
    assert [window.tabs.tabText(i) for i in range(5)] == ["Landmarks", "Fitting", "Expression", "Comparison", "Report"]
    # The slice views show the CT through the cursor, with the three contours.
    for view in window.views.values():
        image, sl = view.current_slice()
        assert image.width() > 100 and sl.values.size > 10_000
        for layer in ("skull", "skin", "reconstruction"):
            assert len(view.contour_lines(layer)) > 50, (view.plane.name, layer)
    # The palette lists every landmark with its status; the 3D view has its actors.
    palette = window.modules["landmarks"]
    assert palette.items["g"].text(1) == "placed" and palette.items["prn"].text(1) == "from hints"
    # The sample's supra M2 are placed but the fit left them out (their depth rays look down into the edentulous
    # mouth): the palette says so, and why in the tooltip.
    assert palette.items["spm2_L"].text(1) == "placed; not fitted" and "inside the skull" in palette.review.text()
    assert "into a cavity" in palette.items["spm2_L"].toolTip(1)
    assert {"skull", "skin", "reconstruction", "landmarks", "needles"} <= set(window.view3d.actors)
    assert (window.ctl.case_dir / "case.json").is_file()  # written as soon as it was open


def test_orientation_letters_follow_the_radiological_convention(window):
    axial = window.views["axial"]
    assert axial.plane.letters == ("R", "L", "A", "P")  # patient left on the screen's right
    # A point to the patient's left is drawn to the right of one to the patient's right.
    c = window.state.cursor_lps
    left, right = axial.to_screen(axial.uv(np.array([c + [20, 0, 0], c - [20, 0, 0]])))
    assert left[0] > right[0]
    anterior, posterior = axial.to_screen(axial.uv(np.array([c - [0, 20, 0], c + [0, 20, 0]])))
    assert anterior[1] < posterior[1]  # anterior up
    assert window.views["sagittal"].plane.letters[0] == "A" and window.views["coronal"].plane.letters[2] == "S"


def _click(qtbot, view, point_lps, **kw):
    x, y = view.to_screen(view.uv(point_lps))[0]
    qtbot.mouseClick(view, Qt.MouseButton.LeftButton, pos=QPoint(int(round(x)), int(round(y))), **kw)


def test_a_click_moves_the_crosshair_in_every_view(window, qtbot):
    axial, coronal = window.views["axial"], window.views["coronal"]
    target = window.state.cursor_lps + np.array([12.0, -9.0, 0.0])
    _click(qtbot, axial, target)
    voxel = float(window.ctl.case.volume.spacing.max())
    np.testing.assert_allclose(window.state.cursor_lps, target, atol=voxel)
    # The coronal view now shows the plane through the new P coordinate.
    _, sl = coronal.current_slice()
    assert abs(sl.origin[1] - window.state.cursor_lps[1]) <= voxel / 2 + 1e-6
    # The mouse wheel steps one slice along the view's normal.
    before = window.state.cursor_lps[2]
    event = QWheelEvent(QPointF(50, 50), QPointF(50, 50), QPoint(0, 0), QPoint(0, 120), Qt.MouseButton.NoButton,
                        Qt.KeyboardModifier.NoModifier, Qt.ScrollPhase.NoScrollPhase, False)  # fmt: skip
    QApplication.sendEvent(axial, event)
    assert window.state.cursor_lps[2] == pytest.approx(before + float(window.ctl.case.volume.spacing.min()))


def test_a_click_places_the_selected_landmark_on_the_bone_and_undo_takes_it_back(window, qtbot):
    ctl, state = window.ctl, window.state
    axial = window.views["axial"]
    g_before = ctl.case.landmarks["g"].point_lps.copy()
    recon_before = ctl.case.reconstruction.mesh.vertices.copy()
    state.set_cursor(g_before)
    # A point on the skull's outline in this slice, about 15 mm from glabella (the click snaps to the outline, so
    # a pixel on it must give a point within one voxel of it).
    seg = ctl.section("skull").cut(2, float(state.cursor_lps[2]))
    expected = seg[np.argmin(np.abs(np.linalg.norm(seg.mean(1) - g_before, axis=1) - 15.0))].mean(0)
    state.set_active("g")
    state.set_placing(True)
    _click(qtbot, axial, expected)
    state.set_placing(False)
    placed = ctl.case.landmarks["g"]
    assert placed.status == "placed"
    voxel = float(ctl.case.volume.spacing.max())
    assert np.linalg.norm(placed.point_lps - expected) <= voxel  # within one voxel of the pixel clicked
    assert placed.point_lps[2] == pytest.approx(state.cursor_lps[2])  # on this slice
    # The face followed (the live refit), and the palette shows the move.
    assert np.abs(ctl.case.reconstruction.mesh.vertices - recon_before).max() > 0.05
    # Ctrl+Z takes it back, Ctrl+Shift+Z does it again (keys go to the active window, as a user's would).
    window.activateWindow()
    qtbot.waitUntil(window.isActiveWindow, timeout=5_000)
    qtbot.keyClick(window, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)
    np.testing.assert_allclose(ctl.case.landmarks["g"].point_lps, g_before)
    np.testing.assert_allclose(ctl.case.reconstruction.mesh.vertices, recon_before, atol=1e-6)
    qtbot.keyClick(window, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier | Qt.KeyboardModifier.ShiftModifier)
    np.testing.assert_allclose(ctl.case.landmarks["g"].point_lps, placed.point_lps)
    qtbot.keyClick(window, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)


def test_dragging_a_landmark_moves_it_along_the_bone_and_refits_on_release(window, qtbot):
    ctl, state = window.ctl, window.state
    axial = window.views["axial"]
    pog_name = "zy_L"
    start = ctl.case.landmarks[pog_name].point_lps.copy()
    state.set_cursor(start)
    x, y = axial.to_screen(axial.uv(start))[0]
    qtbot.mousePress(axial, Qt.MouseButton.LeftButton, pos=QPoint(int(round(x)), int(round(y))))
    for k in range(1, 6):
        qtbot.mouseMove(axial, QPoint(int(round(x)), int(round(y - 2 * k))))
    qtbot.mouseRelease(axial, Qt.MouseButton.LeftButton, pos=QPoint(int(round(x)), int(round(y - 10))))
    moved = ctl.case.landmarks[pog_name].point_lps
    assert np.linalg.norm(moved - start) > 1.0
    # Snapped to the skull: within a fraction of a mm of the bone outline.
    d = ctl.case.skull_context().closest.query(moved[None])[0][0]
    assert d < 0.5
    assert ctl.undo.count() >= 1 and "move zy_L" in ctl.undo.undoText()
    ctl.undo.undo()
    np.testing.assert_allclose(ctl.case.landmarks[pog_name].point_lps, start)


def test_the_case_folder_round_trip(window, qtbot):
    ctl = window.ctl
    ctl.move_landmark("n", ctl.case.landmarks["n"].point_lps + np.array([0.0, 0.0, 1.0]))
    ctl.save_now()
    loaded = load_case(ctl.case_dir)
    for name, lm in ctl.case.landmarks.items():
        assert loaded.landmarks[name].status == lm.status
        np.testing.assert_array_equal(loaded.landmarks[name].point_lps, lm.point_lps)
    assert np.abs(loaded.reconstruction.mesh.vertices - ctl.case.reconstruction.mesh.vertices).max() <= 1e-9
    # `facerecon gui DIR` reopens it: the same state, nothing recomputed but reading the CT for the slices.
    from facerecon.gui.window import MainWindow

    other = MainWindow()
    try:
        other.open(ctl.case_dir)
        assert other.ctl.wait(60) and other.errors == []
        assert other.ctl.last_step_s.keys() <= {"load"}
        np.testing.assert_array_equal(other.ctl.case.landmarks["n"].point_lps, ctl.case.landmarks["n"].point_lps)
        assert other.ctl.case.stale() == [] and other.views["axial"].current_slice() is not None
    finally:
        other.ctl.case_dir = None  # do not autosave over the first window's folder on close
        other.close()
    ctl.undo.undo()


def test_export_and_import_both_slicer_formats(window, tmp_path):
    ctl = window.ctl
    for name in ("out.mrk.json", "out.fcsv"):
        ctl.export_landmarks(tmp_path / name)
    text = (tmp_path / "out.fcsv").read_text()
    assert text.startswith("# Markups fiducial file version") and "CoordinateSystem = LPS" in text
    before = {n: lm.point_lps.copy() for n, lm in ctl.case.landmarks.items() if lm.defined}
    ctl.import_landmarks(tmp_path / "out.fcsv")
    assert ctl.wait(60)
    for n, p in before.items():
        np.testing.assert_allclose(ctl.case.landmarks[n].point_lps, p, atol=1e-5)  # .fcsv keeps 1e-5 mm
    doc = json.loads((tmp_path / "out.mrk.json").read_text())
    assert doc["markups"][0]["coordinateSystem"] == "LPS" and len(doc["markups"][0]["controlPoints"]) == 38


def test_a_bad_file_is_a_dialog_with_one_line_not_a_traceback(window, tmp_path, qtbot):
    bad = tmp_path / "bad.mrk.json"
    bad.write_text("{ not json")
    n = len(window.errors)
    window.guarded(window.ctl.import_landmarks, bad)
    message, details = window.errors[n]
    assert "bad.mrk.json" in message and "\n" not in message and "Traceback" in details
    boxes = [w for w in QApplication.topLevelWidgets() if isinstance(w, QMessageBox) and w.isVisible()]
    assert boxes and boxes[-1].text() == message
    for b in boxes:
        b.close()
    window.errors.clear()


@pytest.mark.alone
def test_a_step_runs_off_the_gui_thread_and_cancel_stops_it(window, qtbot):
    ctl = window.ctl
    before = {n: (lm.status, None if lm.point_lps is None else lm.point_lps.copy())
              for n, lm in ctl.case.landmarks.items()}  # fmt: skip
    ticks: list[float] = []
    timer = QTimer()
    timer.timeout.connect(lambda: ticks.append(time.perf_counter()))
    timer.start(10)
    messages: list[str] = []
    ctl.progress.connect(lambda f, m: messages.append(m))
    ctl.case.skull_registration = None  # register the reference skull again: the step then takes seconds
    ctl.detect()
    assert window.cancel.isEnabled()
    qtbot.waitUntil(lambda: any("ICP" in m or "non-rigid" in m for m in messages), timeout=30_000)
    qtbot.wait(300)
    qtbot.mouseClick(window.cancel, Qt.MouseButton.LeftButton)
    asked = time.perf_counter()
    qtbot.waitUntil(lambda: ctl.busy is None, timeout=5_000)
    stopped = time.perf_counter() - asked
    timer.stop()
    ctl.progress.disconnect()
    ctl.progress.connect(window._progress)
    assert stopped < 1.0
    # The GUI thread kept running its timer while the registration ran (no gap of a quarter second).
    gaps = np.diff(ticks)
    assert len(ticks) > 20 and gaps.max() < 0.25, gaps.max()
    after = {n: (lm.status, lm.point_lps) for n, lm in ctl.case.landmarks.items()}
    for n, (status, p) in before.items():  # the cancelled step left the case as it was
        assert after[n][0] == status and (p is None or np.array_equal(after[n][1], p))
    assert not window.cancel.isEnabled()


def test_a_module_registered_by_entry_point_appears(qapp, tmp_path, monkeypatch):
    """A package's own panel: an entry point in the group facerecon.modules (here a distribution made on the
    spot, found on sys.path as pip would install it)."""
    dist = tmp_path / "extra_panel-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: extra-panel\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[facerecon.modules]\nextra = tests.gui.extra_module:ExtraModule\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from facerecon.gui.modules import discover
    from facerecon.gui.window import MainWindow

    classes, problems = discover()
    assert "extra" in [c.name for c in classes] and problems == []
    w = MainWindow()
    try:
        titles = [w.tabs.tabText(i) for i in range(w.tabs.count())]
        assert titles == ["Landmarks", "Fitting", "Expression", "Comparison", "Report", "Extra (test)"]
    finally:
        w.close()


KILLER = r"""
import sys, numpy as np
from facerecon.session import load_case, save_case
folder = sys.argv[1]
case = load_case(folder)
base = case.landmarks["n"].point_lps.copy()
k = 0
while True:
    k += 1
    case.place_landmark("n", base + [0.0, 0.0, 0.01 * k])
    save_case(case, folder)
    print(k, flush=True)
"""


def test_killing_the_process_at_any_moment_never_spoils_the_case_folder(window, tmp_path):
    """The autosave's writer (save_case) in a process killed with SIGKILL at random moments: the folder always
    loads, and holds the last edit saved or the one being saved."""
    import shutil

    window.ctl.save_now()
    folder = tmp_path / "case"
    shutil.copytree(window.ctl.case_dir, folder)
    rng = np.random.default_rng(7)
    for _ in range(6):
        base = load_case(folder).landmarks["n"].point_lps.copy()  # each run edits the folder the last one left
        proc = subprocess.Popen([sys.executable, "-c", KILLER, str(folder)], stdout=subprocess.PIPE, text=True)
        time.sleep(1.0 + float(rng.uniform(0.0, 0.6)))  # loading takes a moment; then saves run back to back
        os.kill(proc.pid, signal.SIGKILL)
        out = proc.communicate()[0].split()
        proc.wait()
        last = int(out[-1]) if out else 0
        case = load_case(folder)
        k = round((case.landmarks["n"].point_lps[2] - base[2]) / 0.01)
        assert k in (last, last + 1) or (last == 0 and k >= 0), (k, last)
        assert case.reconstruction is not None and case.surfaces is not None
    # A kill mid-write leaves a temporary file beside the real one (never read); the next save removes it.
    save_case(load_case(folder), folder)
    assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == []


@pytest.mark.slow
def test_screenshot_of_the_sample_case(tmp_path):
    """`facerecon gui CT --landmarks F --case DIR --screenshot PNG`: the window with the case, as a PNG, exit 0."""
    exe = Path(sys.executable).with_name("facerecon")
    png = tmp_path / "shot.png"
    proc = subprocess.run([str(exe), "gui", str(CT), "--landmarks", str(LANDMARKS), "--case", str(tmp_path / "c"),
                           "--screenshot", str(png)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    from PyQt6.QtGui import QImage

    image = QImage(str(png))
    assert image.width() >= 1200 and image.height() >= 800
    # Not a blank frame: the 3D view's quarter has the head in it (many distinct colours).
    colours = {image.pixel(x, y) for x in range(image.width() // 2, image.width() * 3 // 4, 7)
               for y in range(image.height() // 8, image.height() // 2, 7)}  # fmt: skip
    assert len(colours) > 200
    assert load_case(tmp_path / "c").reconstruction is not None


def test_an_empty_window_offers_open_and_ctrl_q_quits(qapp, qtbot):
    from facerecon.gui.window import MainWindow

    w = MainWindow()
    w.show()
    qtbot.waitExposed(w)
    assert w.windowTitle() == "facerecon"
    file_menu = w.menuBar().actions()[0].menu()
    labels = [a.text() for a in file_menu.actions()]
    assert {"Open DICOM folder…", "Open volume file…", "Open case folder…", "Recent cases", "Quit"} <= set(labels)
    for view in w.views.values():  # nothing loaded: the views paint without a volume
        view.repaint()
    w.activateWindow()
    qtbot.waitUntil(w.isActiveWindow, timeout=5_000)
    qtbot.keyClick(w, Qt.Key.Key_Q, Qt.KeyboardModifier.ControlModifier)
    qtbot.waitUntil(lambda: not w.isVisible(), timeout=5_000)


def test_selecting_a_landmark_in_the_palette_centres_every_view_on_it(window, qtbot):
    palette = window.modules["landmarks"]
    window.tabs.setCurrentIndex(0)
    target = window.ctl.case.landmarks["me"].point_lps
    rect = palette.tree.visualItemRect(palette.items["me"])
    palette.tree.scrollToItem(palette.items["me"])
    rect = palette.tree.visualItemRect(palette.items["me"])
    qtbot.mouseClick(palette.tree.viewport(), Qt.MouseButton.LeftButton, pos=rect.center())
    assert window.state.active_landmark == "me"
    np.testing.assert_allclose(window.state.cursor_lps, target)
    for view in window.views.values():
        x, y = view.to_screen(view.uv(target))[0]
        assert abs(x - view.width() / 2) < 1 and abs(y - view.height() / 2) < 1, view.plane.name
    # Hiding a layer (View menu, Comparison panel) hides it in the 3D view.
    window.state.set_layer("skin", shown=False)
    assert window.view3d.actors["skin"].GetVisibility() == 0
    window.state.set_layer("skin", shown=True)


def test_a_guide_dragged_over_the_skull_in_the_frontal_3d_view_moves_the_nose(window, qtbot):
    """The hint guides (paper Fig. 7) in the 3D view's front of the skull: dragged over the bone, the nose wing
    that the aperture guide sets follows; undo puts it back."""
    ctl, view = window.ctl, window.view3d
    ctl.import_guides(SAMPLE / "guides.json")
    assert ctl.wait(60)
    for layer in ("skin", "reconstruction"):  # look at the skull itself
        window.state.set_layer(layer, shown=False)
    view.front()
    name = "nasal_aperture_L"
    start = ctl.case.guides.points[name].copy()
    al_before = ctl.case.reconstruction.skin_targets["al_L"].copy()
    ren, w = view.plotter.renderer, view.plotter.interactor

    def qt_pos(p):
        ren.SetWorldPoint(*p, 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        r = w.devicePixelRatioF()
        return QPoint(int(round(x / r)), int(round(w.height() - y / r)))

    a = qt_pos(start)
    assert view.guide_at(a.x(), a.y()) == name
    qtbot.mousePress(w, Qt.MouseButton.LeftButton, pos=a)
    for k in range(1, 7):
        qtbot.mouseMove(w, a + QPoint(2 * k, 0))  # towards the patient's left (screen right in a front view)
    qtbot.mouseRelease(w, Qt.MouseButton.LeftButton, pos=a + QPoint(12, 0))
    moved = ctl.case.guides.points[name]
    try:
        assert moved[0] > start[0] + 1.0  # to the patient's left
        assert ctl.case.skull_context().closest.query(moved[None])[0][0] < 0.5  # on the bone
        assert ctl.case.reconstruction.skin_targets["al_L"][0] > al_before[0] + 0.5  # the nose wing followed
        assert "move guide nasal_aperture_L" in ctl.undo.undoText()
    finally:
        ctl.undo.undo()
        for layer in ("skin", "reconstruction"):
            window.state.set_layer(layer, shown=True)
    np.testing.assert_allclose(ctl.case.guides.points[name], start)


def test_driving_the_case_updates_the_widgets(window, qtbot):
    ctl, palette, axial = window.ctl, window.modules["landmarks"], window.views["axial"]
    me = ctl.case.landmarks["me"]
    window.state.set_cursor(me.point_lps)
    n_painted = axial.painted[0]
    ctl.clear_landmark("me")
    try:
        assert palette.items["me"].text(1) == "pending" and palette.items["me"].font(0).bold()  # next pending
        assert "next pending: <b>me</b>" in palette.review.text()
        assert "me" not in axial.landmark_points()[0]
        qtbot.waitUntil(lambda: axial.painted[0] > n_painted, timeout=5_000)  # and the view repainted
    finally:
        ctl.undo.undo()
    assert palette.items["me"].text(1) == "placed" and "me" in axial.landmark_points()[0]


def test_a_click_on_the_skull_in_the_3d_view_places_the_landmark(window, qtbot):
    ctl, view, state = window.ctl, window.view3d, window.state
    before = ctl.case.landmarks["fe_L"].point_lps.copy()
    state.set_active("fe_L")  # (selecting a landmark centres the views on it: before the camera is set)
    for layer in ("skin", "reconstruction"):
        state.set_layer(layer, shown=False)
    view.front()
    target = ctl.case.landmarks["g"].point_lps + np.array([15.0, 0.0, 10.0])  # forehead, left of glabella
    target = ctl.case.skull_context().closest.query(target[None])[1][0]  # on the bone
    ren, w = view.plotter.renderer, view.plotter.interactor
    ren.SetWorldPoint(*target, 1.0)
    ren.WorldToDisplay()
    x, y, _ = ren.GetDisplayPoint()
    state.set_placing(True)
    try:
        px, py = int(round(x)), int(round(w.height() - y))
        qtbot.mouseClick(w, Qt.MouseButton.LeftButton, pos=QPoint(px, py))
        placed = ctl.case.landmarks["fe_L"].point_lps
        assert np.linalg.norm(placed - target) < 2.0  # the pixel's footprint on the bone, seen from the front
    finally:
        state.set_placing(False)
        ctl.move_landmark("fe_L", before)
        for layer in ("skin", "reconstruction"):
            state.set_layer(layer, shown=True)


def test_a_landmark_dragged_in_the_3d_view_slides_over_the_bone(window, qtbot):
    ctl, view, state = window.ctl, window.view3d, window.state
    for layer in ("skin", "reconstruction"):
        state.set_layer(layer, shown=False)
    state.set_active("n")
    view.front()
    start = ctl.case.landmarks["n"].point_lps.copy()
    ren, w = view.plotter.renderer, view.plotter.interactor
    ren.SetWorldPoint(*start, 1.0)
    ren.WorldToDisplay()
    x, y, _ = ren.GetDisplayPoint()
    a = QPoint(int(round(x)), int(round(w.height() - y)))
    try:
        assert view.point_at(a.x(), a.y()) == ("landmark", "n")
        camera = view.plotter.camera.position
        qtbot.mousePress(w, Qt.MouseButton.LeftButton, pos=a)
        for k in range(1, 6):
            qtbot.mouseMove(w, a + QPoint(0, -2 * k))  # up the forehead
        qtbot.mouseRelease(w, Qt.MouseButton.LeftButton, pos=a + QPoint(0, -10))
        moved = ctl.case.landmarks["n"].point_lps
        assert moved[2] > start[2] + 1.0  # superior
        assert ctl.case.skull_context().closest.query(moved[None])[0][0] < 0.5  # on the bone
        assert view.plotter.camera.position == camera  # the drag did not turn the camera
        assert "move n" in ctl.undo.undoText()
    finally:
        ctl.undo.undo()
        for layer in ("skin", "reconstruction"):
            state.set_layer(layer, shown=True)
    np.testing.assert_allclose(ctl.case.landmarks["n"].point_lps, start)


def test_a_pooled_table_greys_out_sex_and_build(window, qtbot):
    """Choosing the 2023 T-Table in the fitting panel refits with it and greys out sex and build (one pooled depth
    per landmark); back to Rhine & Moore they are live again."""
    panel, ctl = window.modules["fitting"], window.ctl
    try:
        panel.table.setCurrentText("ttable2023")
        assert ctl.wait(120)
        assert not panel.sex.isEnabled() and not panel.build.isEnabled()
        assert "do not apply" in panel.sex.toolTip()
        assert ctl.case.reconstruction.depths["g"]["source"] == "ttable2023 g depth_mm"
    finally:
        panel.table.setCurrentText("rhine1984")
        assert ctl.wait(120)
    assert panel.sex.isEnabled() and panel.build.isEnabled()
    assert ctl.case.reconstruction.depths["g"]["source"].startswith("rhine1984 g")


def test_the_face_model_combo_refits_with_and_without_the_prior(window, qtbot):
    """Choosing the ICT identity modes in the fitting panel refits with the face prior (the record has the 100
    weights, the panel the evidence's noise); back to "none" (the default) it is the template's own shape again."""
    panel, ctl = window.modules["fitting"], window.ctl
    assert ctl.case.reconstruction.face_model == {"model": "none"} and panel.face_model.currentData() == "none"
    without = ctl.case.reconstruction.mesh.vertices.copy()
    try:
        panel.face_model.setCurrentIndex(panel.face_model.findData("ict"))
        assert ctl.wait(120)
        assert ctl.case.fit_choice.face_model == "ict"
        assert len(ctl.case.reconstruction.face_model["weights"]) == 100
        assert "face model: noise landmarks" in panel.info.text()
        # The prior moves the face between the landmarks by millimetres (the sample: ~1 mm median, up to ~9 mm).
        assert np.abs(ctl.case.reconstruction.mesh.vertices - without).max() > 1.0
    finally:
        panel.face_model.setCurrentIndex(panel.face_model.findData("none"))
        assert ctl.wait(120)
    assert ctl.case.reconstruction.face_model == {"model": "none"} and "face model" not in panel.info.text()
    np.testing.assert_allclose(ctl.case.reconstruction.mesh.vertices, without, atol=1e-9)


def test_the_expression_sliders_move_the_head_in_the_3d_view(window, qtbot, tmp_path):
    """The expression panel: the AU12 slider driven from the keyboard pulls the mouth corners of the head in the
    3D view (>= 3 mm) with the skin kept out of the bone; the surprise preset opens the jaw about the skull's
    condyles, the mouth's inside (with the eyes, on the reconstruction's layer) following the lips; the posed
    head saves as a PLY in the fit's vertex order; Neutral gives the fit back."""
    from facerecon.fitting.template import load_template
    from facerecon.volume.mesh import read_ply

    panel, ctl = window.modules["expression"], window.ctl
    poly = window.view3d.meshes["reconstruction"]
    fitted = ctl.case.reconstruction.mesh.vertices.copy()
    template = load_template()
    corners = [int(np.argmin(np.linalg.norm(template.mesh.vertices - template.landmarks[n], axis=1)))
               for n in ("ch_L", "ch_R")]  # fmt: skip
    try:
        slider = panel.sliders["AU12"]
        slider.setFocus()
        qtbot.keyClick(slider, Qt.Key.Key_End)
        assert slider.value() == 100
        assert ctl.wait(120)  # a case read back from its folder registers its skull first (the condyles)
        moved = np.linalg.norm(np.asarray(poly.points) - fitted, axis=1)
        assert min(moved[corners]) >= 3.0, moved[corners]
        assert "kept 0.5 mm out of the bone" in panel.info.text()
        assert ctl.expression == {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0} and panel.preset.currentText() == "custom"
        panel.preset.setCurrentText("surprise")
        assert panel.sliders["AU27"].value() == 40 and panel.sliders["AU12"].value() == 0
        assert "jaw opened" in panel.info.text() and "condyles" in panel.info.text()
        # The eyes and the mouth's inside come with the head: the cavity starts on the posed head's lip edge.
        from facerecon.fitting.mouth import mouth_edge

        parts = np.asarray(window.view3d.meshes["face_parts"].points)
        lips = ctl.posed.vertices[mouth_edge(template.mesh.faces, template.region_mask("lips"))]
        assert np.abs(parts[:, None] - lips[None]).sum(2).min(0).max() < 1e-3
        window.state.set_layer("reconstruction", shown=False)
        assert not window.view3d.actors["face_parts"].GetVisibility()
        window.state.set_layer("reconstruction", shown=True)
        panel.write(tmp_path / "surprise.ply")
        saved = read_ply(tmp_path / "surprise.ply")
        assert np.array_equal(saved.faces, ctl.case.reconstruction.mesh.faces)
        np.testing.assert_allclose(saved.vertices, ctl.posed.vertices, atol=1e-3)  # float32 in the file
    finally:
        neutral = [b for b in panel.widget.findChildren(QPushButton) if b.text() == "Neutral"][0]
        qtbot.mouseClick(neutral, Qt.MouseButton.LeftButton)
    assert ctl.posed is None and np.array_equal(np.asarray(poly.points), fitted)
