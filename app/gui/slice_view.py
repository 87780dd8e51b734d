"""A radiological slice view, painted by Qt from numpy: the CT through the shared cursor, window/level applied by
a lookup, the skull, skin and reconstruction cut by the plane, the crosshair, landmarks, depth needles and guides,
orientation letters. Mouse: left click or drag moves the crosshair (or places / drags a landmark or guide),
wheel scrolls slices, Shift+left or middle drag pans, right drag zooms, Ctrl+left drag sets window/level, double
click maximises. (Measured on these machines: a Qt-painted slice with contours from slab-sorted triangles
repaints in ~15 ms where a VTK view per slice takes ~35 ms; stack-notes.md.)"""

from __future__ import annotations

import numpy as np
from PyQt6.QtCore import QLineF, QPointF, QRectF, Qt, pyqtSignal
from PyQt6.QtGui import QColor, QFont, QImage, QPainter, QPen
from PyQt6.QtWidgets import QWidget

from facerecon.fitting.autolandmarks import LOW_CONFIDENCE
from facerecon.volume.sample import PLANES, Slice, reslice, value_at

from .controller import CaseController
from .state import ViewerState

CONTOUR_COLOURS = {"skull": QColor(242, 230, 190), "skin": QColor(90, 150, 240), "reconstruction": QColor(255, 150, 40)}
PICK_PX = 8.0
SNAP_MM = 10.0


def confidence_colour(lm) -> QColor:
    """Placed: cyan; automatic: red (0) through yellow to green (1) by confidence; others grey."""
    if lm.status == "placed":
        return QColor(80, 220, 255)
    if lm.status == "automatic" and lm.confidence is not None:
        c = float(np.clip(lm.confidence, 0.0, 1.0))
        return QColor(int(255 * min(1.0, 2 * (1 - c))), int(255 * min(1.0, 2 * c)), 40)
    return QColor(150, 150, 150)


class SliceView(QWidget):
    hovered = pyqtSignal(object)  # LPS point under the mouse, or None
    maximizeRequested = pyqtSignal()

    def __init__(self, plane: str, state: ViewerState, controller: CaseController, parent=None) -> None:
        super().__init__(parent)
        self.plane = PLANES[plane]
        self.state, self.ctl = state, controller
        self.setMinimumSize(160, 160)
        self.setMouseTracking(True)
        self.setFocusPolicy(Qt.FocusPolicy.ClickFocus)
        self.zoom = 0.0  # screen px per mm; 0 = fit on the next paint
        self.centre_uv = np.zeros(2)
        self._image: tuple[tuple, QImage, Slice] | None = None
        self._contours: dict[str, tuple[tuple, list[QLineF]]] = {}
        self._drag: dict | None = None
        self.painted = (0, 0.0, 0.0)  # paints so far, when the last one ended, how long it took (bench, tests)
        for sig in (state.cursorChanged, state.windowLevelChanged, state.activeLandmarkChanged, state.layersChanged,
                    controller.surfacesChanged, controller.landmarksChanged, controller.reconstructionChanged,
                    controller.guidesChanged):  # fmt: skip
            sig.connect(self.update)
        state.centreRequested.connect(self.centre_cursor)
        controller.caseOpened.connect(self.reset_view)
        controller.surfacesChanged.connect(self.reset_view)

    # --- coordinates ----------------------------------------------------------------------------------------
    def uv(self, points_lps: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(points_lps)
        return np.stack([p @ self.plane.right, p @ self.plane.down], axis=-1)

    def to_screen(self, uv: np.ndarray) -> np.ndarray:
        if self.zoom == 0.0:  # not painted yet: fit first, as the first paint will
            self._fit()
        return (uv - self.centre_uv) * self.zoom + np.array([self.width() / 2.0, self.height() / 2.0])

    def to_lps(self, x: float, y: float) -> np.ndarray:
        """The LPS point under screen pixel (x, y) on the current slice."""
        if self.zoom == 0.0:
            self._fit()
        u, v = (np.array([x, y]) - np.array([self.width() / 2.0, self.height() / 2.0])) / self.zoom + self.centre_uv
        p = u * self.plane.right + v * self.plane.down
        p[self.plane.axis] = self.state.cursor_lps[self.plane.axis]
        return p

    def centre_cursor(self) -> None:
        if self.zoom == 0.0:
            self._fit()
        self.centre_uv = self.uv(self.state.cursor_lps)[0]
        self._contours = {}
        self.update()

    def reset_view(self) -> None:
        self.zoom = 0.0
        self._image = None
        self._contours = {}
        self.update()

    def _fit(self) -> None:
        vol = self.ctl.case.volume
        if vol is None:
            self.zoom, self.centre_uv = 1.0, self.uv(self.state.cursor_lps)[0]
            return
        lo, hi = vol.bounds_lps()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        uv = self.uv(corners)
        size = uv.max(0) - uv.min(0)
        self.zoom = 0.95 * min(self.width() / max(size[0], 1.0), self.height() / max(size[1], 1.0))
        self.centre_uv = 0.5 * (uv.max(0) + uv.min(0))

    # --- what is drawn --------------------------------------------------------------------------------------
    def current_slice(self) -> tuple[QImage, Slice] | None:
        vol = self.ctl.case.volume
        if vol is None:
            return None
        pos = float(self.state.cursor_lps[self.plane.axis])
        spacing = float(vol.spacing.min())
        key = (id(vol), round(pos / spacing), self.state.window, self.state.level)
        if self._image is None or self._image[0] != key:
            sl = reslice(vol, self.plane, pos)
            lo = self.state.level - self.state.window / 2.0
            grey = np.clip((sl.values - lo) * (255.0 / self.state.window), 0, 255).astype(np.uint8)
            grey = np.ascontiguousarray(grey)
            h, w = grey.shape
            image = QImage(grey.data, w, h, w, QImage.Format.Format_Grayscale8).copy()
            self._image = (key, image, sl)
        return self._image[1], self._image[2]

    def contour_lines(self, layer: str) -> list[QLineF]:
        sec = self.ctl.section(layer)
        if sec is None:
            return []
        pos = float(self.state.cursor_lps[self.plane.axis])
        key = (id(sec), pos, self.zoom, tuple(self.centre_uv), self.width(), self.height())
        cached = self._contours.get(layer)
        if cached is None or cached[0] != key:
            seg = sec.cut(self.plane.axis, pos)
            xy = self.to_screen(self.uv(seg.reshape(-1, 3))).reshape(-1, 4)
            cached = (key, [QLineF(a, b, c, d) for a, b, c, d in xy.tolist()])
            self._contours[layer] = cached
        return cached[1]

    def paintEvent(self, event) -> None:  # noqa: N802 - Qt's name
        import time

        t0 = time.perf_counter()
        if self.zoom == 0.0:
            self._fit()
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(0, 0, 0))
        current = self.current_slice()
        if current is not None:
            image, sl = current
            du, dv = float(np.linalg.norm(sl.du)), float(np.linalg.norm(sl.dv))
            u0, v0 = self.uv(sl.origin)[0] - 0.5 * np.array([du, dv])
            corners = np.array([[u0, v0], [u0 + du * image.width(), v0 + dv * image.height()]])
            (x0, y0), (x1, y1) = self.to_screen(corners)
            p.drawImage(QRectF(x0, y0, x1 - x0, y1 - y0), image)
        for layer in ("skin", "skull", "reconstruction"):
            if self.state.layers[layer][0]:
                pen = QPen(CONTOUR_COLOURS[layer], 1.3 if layer == "reconstruction" else 1.0)
                p.setPen(pen)
                lines = self.contour_lines(layer)
                if lines:
                    p.drawLines(lines)
        self._paint_crosshair(p)
        if self.state.layers["needles"][0]:
            self._paint_needles(p)
        self._paint_guides(p)
        if self.state.layers["landmarks"][0]:
            self._paint_landmarks(p)
        self._paint_letters(p)
        p.end()
        self.painted = (self.painted[0] + 1, time.perf_counter(), time.perf_counter() - t0)  # count, end, seconds

    def _paint_crosshair(self, p: QPainter) -> None:
        x, y = self.to_screen(self.uv(self.state.cursor_lps))[0]
        p.setPen(QPen(QColor(255, 220, 0, 170), 1.0))
        p.drawLine(QLineF(0, y, self.width(), y))
        p.drawLine(QLineF(x, 0, x, self.height()))

    def _near_slice(self, points: np.ndarray, tol_mm: float | None = None) -> np.ndarray:
        vol = self.ctl.case.volume
        tol = tol_mm if tol_mm is not None else (0.5 * float(vol.spacing.max()) + 1.0 if vol is not None else 1.5)
        return np.abs(points[:, self.plane.axis] - self.state.cursor_lps[self.plane.axis]) <= tol

    def landmark_points(self) -> tuple[list[str], np.ndarray]:
        lms = [(n, lm) for n, lm in self.ctl.case.landmarks.items() if lm.defined]
        if not lms:
            return [], np.zeros((0, 3))
        return [n for n, _ in lms], np.array([lm.point_lps for _, lm in lms])

    def _paint_landmarks(self, p: QPainter) -> None:
        names, pts = self.landmark_points()
        if not names:
            return
        near = self._near_slice(pts)
        xy = self.to_screen(self.uv(pts))
        p.setFont(QFont("DejaVu Sans", 8))
        for name, (x, y), shown in zip(names, xy, near, strict=True):
            if not shown:
                continue
            lm = self.ctl.case.landmarks[name]
            active = name == self.state.active_landmark
            p.setPen(QPen(QColor(255, 255, 255) if active else QColor(0, 0, 0), 2.0 if active else 1.0))
            p.setBrush(confidence_colour(lm))
            r = 5.5 if active else 4.0
            p.drawEllipse(QPointF(x, y), r, r)
            p.setPen(QColor(255, 255, 255))
            low = " ?" if lm.status == "automatic" and (lm.confidence or 0) < LOW_CONFIDENCE else ""
            p.drawText(QPointF(x + 6, y - 6), name + low)
        p.setBrush(Qt.BrushStyle.NoBrush)

    def _paint_needles(self, p: QPainter) -> None:
        """Each depth needle where it crosses this slice (an x), or its projection when it lies in it."""
        pos = self.state.cursor_lps[self.plane.axis]
        p.setPen(QPen(QColor(120, 200, 255), 1.2))
        for a, b in self.ctl.needles().values():
            da, db = a[self.plane.axis] - pos, b[self.plane.axis] - pos
            if abs(da) <= 1.0 and abs(db) <= 1.0:
                (x0, y0), (x1, y1) = self.to_screen(self.uv(np.array([a, b])))
                p.drawLine(QLineF(x0, y0, x1, y1))
            elif da * db < 0:
                c = a + (b - a) * (da / (da - db))
                x, y = self.to_screen(self.uv(c))[0]
                p.drawLine(QLineF(x - 3, y - 3, x + 3, y + 3))
                p.drawLine(QLineF(x - 3, y + 3, x + 3, y - 3))

    def guide_points(self) -> tuple[list[str], np.ndarray]:
        g = self.ctl.case.guides
        if g is None or not g.points:
            return [], np.zeros((0, 3))
        return list(g.points), np.array(list(g.points.values()))

    def _paint_guides(self, p: QPainter) -> None:
        names, pts = self.guide_points()
        if not names:
            return
        near = self._near_slice(pts, 2.0)
        p.setPen(QPen(QColor(200, 120, 255), 1.5))
        for (x, y), shown in zip(self.to_screen(self.uv(pts)), near, strict=True):
            if shown:
                p.drawPolygon([QPointF(x, y - 5), QPointF(x + 5, y), QPointF(x, y + 5), QPointF(x - 5, y)])

    def _paint_letters(self, p: QPainter) -> None:
        left, right, top, bottom = self.plane.letters
        p.setPen(QColor(255, 255, 120))
        p.setFont(QFont("DejaVu Sans", 11, QFont.Weight.Bold))
        w, h = self.width(), self.height()
        p.drawText(QRectF(4, h / 2 - 10, 20, 20), Qt.AlignmentFlag.AlignCenter, left)
        p.drawText(QRectF(w - 24, h / 2 - 10, 20, 20), Qt.AlignmentFlag.AlignCenter, right)
        p.drawText(QRectF(w / 2 - 10, 2, 20, 20), Qt.AlignmentFlag.AlignCenter, top)
        p.drawText(QRectF(w / 2 - 10, h - 22, 20, 20), Qt.AlignmentFlag.AlignCenter, bottom)
        p.setFont(QFont("DejaVu Sans", 9))
        pos = self.state.cursor_lps[self.plane.axis]
        p.drawText(QPointF(6, 14), f"{self.plane.name}  {'LPS'[self.plane.axis]} {pos:+.1f} mm")

    # --- picking and snapping -------------------------------------------------------------------------------
    def pick(self, x: float, y: float) -> tuple[str, str] | None:
        """The landmark or guide drawn within a few pixels of (x, y): ("landmark" | "guide", name)."""
        best = None
        for kind, (names, pts) in (("landmark", self.landmark_points()), ("guide", self.guide_points())):
            if not names:
                continue
            near = self._near_slice(pts, None if kind == "landmark" else 2.0)
            d = np.linalg.norm(self.to_screen(self.uv(pts)) - np.array([x, y]), axis=1)
            d[~near] = np.inf
            k = int(np.argmin(d))
            if d[k] <= PICK_PX and (best is None or d[k] < best[0]):
                best = (d[k], kind, names[k])
        return None if best is None else (best[1], best[2])

    def snap(self, point_lps: np.ndarray) -> np.ndarray:
        """The nearest point of the skull's outline in this slice (within 10 mm), else the point itself."""
        sec = self.ctl.section("skull")
        if sec is None:
            return point_lps
        seg = sec.cut(self.plane.axis, float(point_lps[self.plane.axis]))
        if not len(seg):
            return point_lps
        a, b = seg[:, 0], seg[:, 1]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", point_lps - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        q = a + t[:, None] * ab
        d = np.linalg.norm(q - point_lps, axis=1)
        k = int(np.argmin(d))
        return q[k] if d[k] <= SNAP_MM else point_lps

    # --- mouse and keys -------------------------------------------------------------------------------------
    def mousePressEvent(self, e) -> None:  # noqa: N802
        x, y = e.position().x(), e.position().y()
        mods = e.modifiers()
        button = e.button()
        if button == Qt.MouseButton.MiddleButton or (button == Qt.MouseButton.LeftButton
                                                     and mods & Qt.KeyboardModifier.ShiftModifier):  # fmt: skip
            self._drag = {"mode": "pan", "start": (x, y), "centre": self.centre_uv.copy()}
        elif button == Qt.MouseButton.RightButton:
            self._drag = {"mode": "zoom", "start": (x, y), "zoom": self.zoom, "anchor": self.to_lps(x, y)}
        elif button == Qt.MouseButton.LeftButton and mods & Qt.KeyboardModifier.ControlModifier:
            self._drag = {"mode": "wl", "start": (x, y), "wl": (self.state.window, self.state.level)}
        elif button == Qt.MouseButton.LeftButton:
            hit = self.pick(x, y)
            if self.state.placing and self.state.active_landmark and hit != ("landmark", self.state.active_landmark):
                hit = None  # placing: a click places, even next to another landmark (as in 3D Slicer)
            if hit is not None:
                kind, name = hit
                if kind == "landmark":
                    self.state.set_active(name)
                before = self.ctl.case.landmarks.get(name) if kind == "landmark" else self.ctl.case.guides.points[name]
                self._drag = {"mode": kind, "name": name, "before": before, "moved": False}
            elif self.state.placing and self.state.active_landmark:
                name = self.state.active_landmark
                self.ctl.move_landmark(name, self.snap(self.to_lps(x, y)))
                self.state.set_cursor(self.ctl.case.landmarks[name].point_lps)
                self._drag = None
            else:
                self._drag = {"mode": "cursor"}
                self.state.set_cursor(self.to_lps(x, y))

    def mouseMoveEvent(self, e) -> None:  # noqa: N802
        x, y = e.position().x(), e.position().y()
        here = self.to_lps(x, y)
        self.hovered.emit(here)
        d = self._drag
        if d is None:
            return
        if d["mode"] == "cursor":
            self.state.set_cursor(here)
        elif d["mode"] == "pan":
            self.centre_uv = d["centre"] - (np.array([x, y]) - np.array(d["start"])) / self.zoom
            self._contours = {}
            self.update()
        elif d["mode"] == "zoom":
            self.zoom = float(np.clip(d["zoom"] * np.exp(-(y - d["start"][1]) / 150.0), 0.05, 80.0))
            a = self.uv(d["anchor"])[0]  # the point under the press stays under the mouse
            half = np.array([self.width() / 2.0, self.height() / 2.0])
            self.centre_uv = a - (np.array(d["start"]) - half) / self.zoom
            self._contours = {}
            self.update()
        elif d["mode"] == "wl":
            w0, l0 = d["wl"]
            self.state.set_window_level(w0 * np.exp((x - d["start"][0]) / 200.0), l0 - (y - d["start"][1]) * 2.0)
        elif d["mode"] == "landmark":
            d["moved"] = True
            self.ctl.move_landmark(d["name"], self.snap(here), final=False)
        elif d["mode"] == "guide":
            d["moved"] = True
            self.ctl.move_guide(d["name"], here, final=False)

    def mouseReleaseEvent(self, e) -> None:  # noqa: N802
        d, self._drag = self._drag, None
        if d is None:
            return
        x, y = e.position().x(), e.position().y()
        if d["mode"] == "landmark" and d["moved"]:
            self.ctl.move_landmark(d["name"], self.snap(self.to_lps(x, y)), before=d["before"])
        elif d["mode"] == "guide" and d["moved"]:
            self.ctl.move_guide(d["name"], self.to_lps(x, y), before=d["before"].copy())
        elif d["mode"] == "landmark":
            lm = self.ctl.case.landmarks[d["name"]]
            if lm.point_lps is not None:
                self.state.set_cursor(lm.point_lps)

    def mouseDoubleClickEvent(self, e) -> None:  # noqa: N802
        self.maximizeRequested.emit()

    def wheelEvent(self, e) -> None:  # noqa: N802
        vol = self.ctl.case.volume
        step = float(vol.spacing.min()) if vol is not None else 1.0
        n = 1 if e.angleDelta().y() > 0 else -1
        p = self.state.cursor_lps.copy()
        p[self.plane.axis] += n * step
        if vol is not None:
            lo, hi = vol.bounds_lps()
            p[self.plane.axis] = np.clip(p[self.plane.axis], lo[self.plane.axis], hi[self.plane.axis])
        self.state.set_cursor(p)

    def leaveEvent(self, e) -> None:  # noqa: N802
        self.hovered.emit(None)

    def resizeEvent(self, e) -> None:  # noqa: N802
        self._contours = {}
        super().resizeEvent(e)

    def hu_at(self, point_lps) -> float | None:
        vol = self.ctl.case.volume
        if vol is None:
            return None
        v = value_at(vol, point_lps)[0]
        return None if np.isnan(v) else float(v)
