"""The 3D view (pyvistaqt): the skull, the translucent true skin and the reconstruction (plain or coloured by
its signed error; its eyes and the mouth's inside with it, following the expression), landmarks coloured by
status and confidence, their depth needles, the crosshair point; a click on the skull places the active
landmark while placing is on. Rendered on demand only (no timer), and off the slice views' path: a slice drag
never waits for this view."""

from __future__ import annotations

import numpy as np
import pyvista as pv
from PyQt6.QtCore import QTimer, pyqtSignal
from PyQt6.QtWidgets import QVBoxLayout, QWidget
from pyvistaqt import QtInteractor

from facerecon.fitting.evaluate import COLOUR_LIMIT_MM, error_colours
from facerecon.render import BONE_RGB, SKIN_RGB, VIEWS, centre_radius, set_view, to_pyvista
from facerecon.volume.mesh import Mesh

from .controller import CaseController
from .slice_view import confidence_colour
from .state import ViewerState

TRUTH_RGB = (0.35, 0.55, 0.95)


def plain(n: int) -> np.ndarray:
    """(n, 3) uint8 skin colour: the reconstruction without its heat map."""
    return np.tile(np.array([int(255 * c) for c in SKIN_RGB], np.uint8), (n, 1))


class View3D(QWidget):
    maximizeRequested = pyqtSignal()

    def __init__(self, state: ViewerState, controller: CaseController, parent=None) -> None:
        super().__init__(parent)
        self.state, self.ctl = state, controller
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.plotter = QtInteractor(self, auto_update=False, multi_samples=0)
        self.plotter.set_background("#1d232b")
        layout.addWidget(self.plotter.interactor)
        self.actors: dict[str, object] = {}
        self.meshes: dict[str, pv.PolyData] = {}
        self.render_s: list[float] = []
        # Slice interaction stays off the 3D render path (0.1-0.2 s a frame here, Mesa on 2 cores): the 3D view is
        # drawn when the changes pause for 150 ms (a drag's many changes in one frame, after it), as ITK-SNAP's 3D
        # view does not follow a crosshair drag either.
        self._pending = QTimer(self)
        self._pending.setSingleShot(True)
        self._pending.setInterval(150)
        self._pending.timeout.connect(self.render)
        controller.surfacesChanged.connect(self.rebuild)
        controller.caseOpened.connect(self.rebuild)
        controller.reconstructionChanged.connect(self.update_reconstruction)
        controller.expressionChanged.connect(self.update_reconstruction)
        controller.comparisonChanged.connect(self.update_reconstruction)
        controller.landmarksChanged.connect(self.update_landmarks)
        controller.guidesChanged.connect(self.update_landmarks)
        state.layersChanged.connect(self.update_layers)
        state.activeLandmarkChanged.connect(self.update_landmarks)
        state.cursorChanged.connect(self.update_cursor)
        state.centreRequested.connect(self.centre_cursor)
        # Placing a landmark, and dragging a guide over the skull, take the left button from the camera: a Qt event
        # filter sees the press first and keeps it from VTK when it is ours.
        self._drag: tuple[str, str, object] | None = None  # (landmark | guide, name, its state when grabbed)
        self.plotter.interactor.installEventFilter(self)

    # --- scene ----------------------------------------------------------------------------------------------
    def _add(self, mesh, **kw):
        """An actor added without drawing, and without pyvista moving the camera to frame it."""
        return self.plotter.add_mesh(mesh, render=False, reset_camera=False, **kw)

    def rebuild(self) -> None:
        self.plotter.clear_actors()
        self.actors, self.meshes = {}, {}
        s = self.ctl.case.surfaces
        if s is not None:
            for name, mesh, colour in (("skull", s.skull, BONE_RGB), ("skin", s.skin, TRUTH_RGB)):
                if not len(mesh.faces):
                    continue
                poly = to_pyvista(mesh)
                self.meshes[name] = poly
                self.actors[name] = self._add(poly, color=colour, smooth_shading=True, specular=0.15,
                                                          opacity=self.state.layers[name][1], name=name,
                                                          pickable=name == "skull")  # fmt: skip
            centre, radius = centre_radius(s.skin if len(s.skin.faces) else s.skull)
            set_view(self.plotter, centre, radius * 0.9, "front")
        self.update_reconstruction(render=False)
        self.update_landmarks(render=False)
        self.update_cursor(render=False)
        self.update_layers()

    def update_reconstruction(self, render: bool = True) -> None:
        r = self.ctl.case.reconstruction
        if r is None:
            if "reconstruction" in self.actors:
                self.plotter.remove_actor(self.actors.pop("reconstruction"), render=False)
                self.meshes.pop("reconstruction", None)
        else:
            poly = self.meshes.get("reconstruction")
            if poly is None or poly.n_points != len(r.mesh.vertices):
                poly = to_pyvista(r.mesh)
                self.meshes["reconstruction"] = poly
                poly.point_data["rgb"] = plain(poly.n_points)
                self.actors["reconstruction"] = self._add(
                    poly, scalars="rgb", rgb=True, smooth_shading=True, specular=0.15, name="reconstruction",
                    pickable=False)
            shown = self.ctl.shown_head()
            if not np.array_equal(poly.points, shown):
                poly.points = shown
                poly.point_data["Normals"] = Mesh(shown, r.mesh.faces).vertex_normals()
            self._colour_reconstruction()
        self._update_face_parts(r is not None)
        self.update_needles(render=False)
        self.update_layers(render=render)

    def _update_face_parts(self, fitted: bool) -> None:
        """The eyes and the mouth's inside with the head as shown (one actor, with the reconstruction's layer)."""
        parts = self.ctl.face_parts() if fitted else []
        if not parts:
            if "face_parts" in self.actors:
                self.plotter.remove_actor(self.actors.pop("face_parts"), render=False)
                self.meshes.pop("face_parts", None)
            return
        joined = Mesh.joined([m for m, _ in parts])
        poly = self.meshes.get("face_parts")
        if poly is None or poly.n_points != len(joined.vertices):
            if "face_parts" in self.actors:
                self.plotter.remove_actor(self.actors.pop("face_parts"), render=False)
            poly = to_pyvista(joined)
            poly.point_data["rgb"] = np.vstack([rgb for _, rgb in parts])
            self.meshes["face_parts"] = poly
            self.actors["face_parts"] = self._add(poly, scalars="rgb", rgb=True, smooth_shading=True, specular=0.3,
                                                  name="face_parts", pickable=False)  # fmt: skip
        elif not np.array_equal(poly.points, joined.vertices):
            poly.points = joined.vertices
            poly.point_data["Normals"] = joined.vertex_normals()

    def _colour_reconstruction(self) -> None:
        poly = self.meshes.get("reconstruction")
        if poly is None:
            return
        cmp_ = self.ctl.case.comparison
        if self.state.heat_map and cmp_ is not None and len(cmp_.evaluation.recon_signed) == poly.n_points:
            poly.point_data["rgb"] = error_colours(cmp_.evaluation.recon_signed, COLOUR_LIMIT_MM)
        else:
            poly.point_data["rgb"] = plain(poly.n_points)

    def update_landmarks(self, render: bool = True) -> None:
        for key in ("landmarks", "active", "guides"):
            if key in self.actors:
                self.plotter.remove_actor(self.actors.pop(key), render=False)
        g = self.ctl.case.guides
        if g is not None and g.points:  # the hint guides (paper Fig. 7): nasal aperture, spine, canines
            self.actors["guides"] = self._add(pv.PolyData(np.array(list(g.points.values()))),
                                                          color=(0.78, 0.47, 1.0), point_size=9, pickable=False,
                                                          render_points_as_spheres=True, name="guides")  # fmt: skip
        lms = [(n, lm) for n, lm in self.ctl.case.landmarks.items() if lm.defined]
        if lms:
            cloud = pv.PolyData(np.array([lm.point_lps for _, lm in lms]))
            cloud.point_data["rgb"] = np.array([confidence_colour(lm).getRgb()[:3] for _, lm in lms], np.uint8)
            self.actors["landmarks"] = self._add(cloud, scalars="rgb", rgb=True, point_size=10,
                                                             render_points_as_spheres=True, pickable=False,
                                                             name="landmarks")  # fmt: skip
            active = self.state.active_landmark
            lm = self.ctl.case.landmarks.get(active) if active else None
            if lm is not None and lm.defined:
                self.actors["active"] = self._add(pv.PolyData(lm.point_lps[None]), color="white",
                                                              point_size=16, pickable=False, name="active",
                                                              render_points_as_spheres=True)
        self.update_layers(render=render)

    def update_needles(self, render: bool = True) -> None:
        if "needles" in self.actors:
            self.plotter.remove_actor(self.actors.pop("needles"), render=False)
        needles = list(self.ctl.needles().values())
        if needles:
            pts = np.array([p for ab in needles for p in ab])
            lines = np.hstack([[2, 2 * k, 2 * k + 1] for k in range(len(needles))])
            self.actors["needles"] = self._add(pv.PolyData(pts, lines=lines), color=(0.47, 0.78, 1.0),
                                                           line_width=2, pickable=False, name="needles")  # fmt: skip
        if render:
            self.request_render()

    def update_cursor(self, render: bool = True) -> None:
        if self.ctl.case.surfaces is None:
            return
        point = self.meshes.get("cursor")
        if point is None:
            point = self.meshes["cursor"] = pv.PolyData(self.state.cursor_lps[None].copy())
            self.actors["cursor"] = self._add(point, color="yellow", point_size=8, name="cursor",
                                                          render_points_as_spheres=True, pickable=False)  # fmt: skip
        else:
            point.points = self.state.cursor_lps[None].copy()
        if render:
            self.request_render()

    def request_render(self) -> None:
        """Render when the changes pause (coalescing a drag's changes into one frame)."""
        self._pending.start()

    def update_layers(self, render: bool = True) -> None:
        for name, actor in self.actors.items():
            layer = {"active": "landmarks", "guides": "landmarks", "face_parts": "reconstruction"}.get(name, name)
            if layer in self.state.layers:
                shown, opacity = self.state.layers[layer]
                actor.SetVisibility(bool(shown))
                if name in ("skull", "skin", "reconstruction", "face_parts"):
                    actor.GetProperty().SetOpacity(opacity)
        self._colour_reconstruction()
        if render:
            self.request_render()

    def centre_cursor(self) -> None:
        self.plotter.camera.focal_point = self.state.cursor_lps.tolist()
        self.plotter.reset_camera_clipping_range()
        self.request_render()

    def front(self) -> None:
        """The camera on the head's front (the frontal view of the skull the guides are drawn on)."""
        s = self.ctl.case.surfaces
        det = self.ctl.case.detection
        if s is None:
            return
        centre, radius = centre_radius(s.skull)
        view = (det.frame.anterior, det.frame.superior) if det is not None else VIEWS["front"][:2]
        set_view(self.plotter, centre, radius * 0.9, view)
        self.render()

    def render(self) -> None:
        import time

        self._pending.stop()
        t = time.perf_counter()
        self.plotter.render()
        self.render_s.append(time.perf_counter() - t)

    # --- picking --------------------------------------------------------------------------------------------
    def _display(self, x: float, y: float) -> tuple[float, float]:
        """VTK display coordinates (origin bottom left, device pixels) of a Qt position in the interactor."""
        w = self.plotter.interactor
        r = w.devicePixelRatioF()
        return x * r, (w.height() - y) * r

    def pick_skull(self, x: float, y: float) -> np.ndarray | None:
        """The skull surface point under Qt position (x, y) of the 3D view, or None: the camera's ray through the
        pixel, cast against the skull by the same ray caster the fit uses (exact, and independent of VTK's
        pickers and of what is drawn over the skull)."""
        c = self.ctl.case
        if c.surfaces is None or not len(c.surfaces.skull.faces):
            return None
        ren = self.plotter.renderer
        dx, dy = self._display(x, y)
        ends = []
        for depth in (0.0, 1.0):  # the near and the far clipping plane
            ren.SetDisplayPoint(dx, dy, depth)
            ren.DisplayToWorld()
            w = np.array(ren.GetWorldPoint())
            ends.append(w[:3] / w[3])
        hits = c.skull_context().caster.first_hit(ends[0][None], (ends[1] - ends[0])[None])
        if not hits.hit[0]:
            return None
        return hits.points(c.surfaces.skull)[0]

    def point_at(self, x: float, y: float, tol_px: float = 8.0) -> tuple[str, str] | None:
        """The landmark or hint guide drawn within `tol_px` of Qt position (x, y): ("landmark" | "guide", name).
        Only points on the camera's side of the skull count (the first skull hit along the pixel's ray lies
        within 3 mm of them), so a landmark behind the head is not grabbed through it."""
        if not self.state.layers["landmarks"][0]:
            return None
        c = self.ctl.case
        candidates = [("landmark", n, lm.point_lps) for n, lm in c.landmarks.items() if lm.defined]
        if c.guides is not None:
            candidates += [("guide", n, p) for n, p in c.guides.points.items()]
        ren = self.plotter.renderer
        dx, dy = self._display(x, y)
        best = None
        for kind, name, p in candidates:
            ren.SetWorldPoint(*p, 1.0)
            ren.WorldToDisplay()
            px, py, _ = ren.GetDisplayPoint()
            d = float(np.hypot(px - dx, py - dy))
            if d <= tol_px and (best is None or d < best[0]):
                best = (d, kind, name, p)
        if best is None:
            return None
        hit = self.pick_skull(x, y)
        if hit is not None and np.linalg.norm(hit - best[3]) > 3.0 and self._behind(best[3], hit):
            return None
        return best[1], best[2]

    def guide_at(self, x: float, y: float, tol_px: float = 8.0) -> str | None:
        """The hint guide drawn within `tol_px` of Qt position (x, y)."""
        hit = self.point_at(x, y, tol_px)
        return hit[1] if hit is not None and hit[0] == "guide" else None

    def _behind(self, point: np.ndarray, hit: np.ndarray) -> bool:
        camera = np.array(self.plotter.camera.position)
        return float(np.linalg.norm(point - camera)) > float(np.linalg.norm(hit - camera))

    def eventFilter(self, obj, event) -> bool:  # noqa: N802 - Qt's name
        from PyQt6.QtCore import QEvent, Qt

        kind = event.type()
        if kind == QEvent.Type.MouseButtonDblClick and event.button() == Qt.MouseButton.LeftButton:
            self.maximizeRequested.emit()  # as in the slice views (VTK would take it as two clicks)
            return True
        if kind == QEvent.Type.MouseButtonPress and event.button() == Qt.MouseButton.LeftButton:
            x, y = event.position().x(), event.position().y()
            grabbed = self.point_at(x, y)
            active = self.state.active_landmark
            if self.state.placing and active and grabbed != ("landmark", active):
                point = self.pick_skull(x, y)
                if point is not None:
                    self.ctl.move_landmark(active, point)
                    self.state.set_cursor(point)
                    return True
            if grabbed is not None:
                what, name = grabbed
                if what == "landmark":
                    self.state.set_active(name)
                c = self.ctl.case
                before = c.landmarks[name] if what == "landmark" else c.guides.points[name].copy()
                self._drag = (what, name, before)
                return True
        elif kind == QEvent.Type.MouseMove and self._drag is not None:
            what, name, _ = self._drag
            point = self.pick_skull(event.position().x(), event.position().y())
            if point is not None:  # along the skull's surface, as the mouse goes
                if what == "landmark":
                    self.ctl.move_landmark(name, point, final=False)
                else:
                    self.ctl.move_guide(name, point, final=False)
                self.update_landmarks()
            return True
        elif kind == QEvent.Type.MouseButtonRelease and self._drag is not None:
            (what, name, before), self._drag = self._drag, None
            point = self.pick_skull(event.position().x(), event.position().y())
            if what == "landmark":
                here = self.ctl.case.landmarks[name].point_lps
                self.ctl.move_landmark(name, point if point is not None else here, before=before)
            else:
                self.ctl.move_guide(name, point if point is not None else self.ctl.case.guides.points[name],
                                    before=before)
            return True
        return super().eventFilter(obj, event)

    def close(self) -> bool:
        self.plotter.close()
        return super().close()
