"""Off-screen renders for reports and previews (pyvista / VTK through Mesa's software GL)."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.volume.files import atomic_write_bytes
from facerecon.volume.mesh import Mesh, split_at_uv_seams

SKIN_RGB = (0.93, 0.76, 0.65)
BONE_RGB = (0.95, 0.92, 0.82)

#: Camera directions in LPS for the standard anatomical views: (from where the camera looks, view up).
VIEWS = {
    "front": (np.array([0.0, -1.0, 0.0]), (0.0, 0.0, 1.0)),  # from anterior (-P)
    "left": (np.array([1.0, 0.0, 0.0]), (0.0, 0.0, 1.0)),  # from the patient's left (+L)
    "oblique": (np.array([0.6, -0.8, 0.15]), (0.0, 0.0, 1.0)),
}


def to_pyvista(mesh: Mesh, *, normals: bool = True):
    """A pyvista PolyData of `mesh`, with our outward vertex normals active (so no renormalising filter runs)."""
    import pyvista as pv

    faces = np.hstack([np.full((mesh.n_triangles, 1), 3, np.int64), mesh.faces]).ravel()
    poly = pv.PolyData(mesh.vertices, faces)
    if normals:
        poly.point_data["Normals"] = mesh.vertex_normals()
        poly.point_data.active_normals_name = "Normals"
    return poly


def offscreen_plotter(shape: tuple[int, int], window_size: tuple[int, int]):
    """A pyvista plotter rendering off-screen. Off-screen is this plotter's own argument: the module-wide
    ``pyvista.OFF_SCREEN`` flag is left alone, as pyvistaqt's interactors in a GUI process read it."""
    if not os.environ.get("DISPLAY"):
        # No X server: go straight to EGL (Mesa's software rasteriser) instead of failing over from X with a warning.
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    return pv.Plotter(off_screen=True, shape=shape, window_size=list(window_size), border=False)


@contextmanager
def panels(shape: tuple[int, int], window_size: tuple[int, int]):
    """An off-screen plotter of `shape` subplots, closed however the drawing ends."""
    plotter = offscreen_plotter(shape, window_size)
    try:
        yield plotter
    finally:
        plotter.close()


def centre_radius(mesh: Mesh) -> tuple[np.ndarray, float]:
    """Centre and half-diagonal of a mesh's bounding box (camera framing)."""
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    return 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))


def set_view(plotter, centre: np.ndarray, radius: float, view: str | tuple) -> None:
    """Camera on `view` (a VIEWS name, or ``(direction towards the camera, up)`` in LPS) around `centre`."""
    direction, up = VIEWS[view] if isinstance(view, str) else view
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    up = tuple(float(c) for c in up)
    plotter.camera.focal_point = centre.tolist()
    plotter.camera.position = (centre + direction * radius * 3.2).tolist()
    plotter.camera.up = up
    plotter.camera.view_angle = 30.0
    plotter.reset_camera_clipping_range()


def render_skull_in_skin(
    skin: Mesh, skull: Mesh, path: str | Path, *, title: str = "", window_size=(1400, 760), skin_opacity=0.35,
    provenance: dict[str, str] | None = None,
) -> Path:
    """Front and left views of the skull inside a translucent skin, written atomically as PNG."""
    path = Path(path)
    with panels((1, 2), window_size) as plotter:
        skin_pv, skull_pv = to_pyvista(skin, normals=False), to_pyvista(skull, normals=False)
        centre, radius = centre_radius(skin)
        for col, view in enumerate(("front", "left")):
            plotter.subplot(0, col)
            plotter.set_background("#1d232b")
            # pyvista's smooth shading (its own normals, Phong) renders the 1 mm terraces of a CT isosurface far
            # less harshly than Gouraud shading with our vertex normals (compared side by side on the VHF skull).
            plotter.add_mesh(skull_pv, color=BONE_RGB, smooth_shading=True, specular=0.2)
            plotter.add_mesh(skin_pv, color=SKIN_RGB, opacity=skin_opacity, smooth_shading=True)
            label = {"front": "front (anterior)", "left": "left side"}[view]
            plotter.add_text(f"{title}  {label}".strip(), font_size=10, color="white")
            set_view(plotter, centre, radius, view)
        image = plotter.screenshot(return_img=True)
    write_png(image, path, provenance)
    return path


def png_bytes(image: np.ndarray, text: dict[str, str] | None = None) -> bytes:
    """Encode an (H, W, 3|4) uint8 screenshot as PNG; `text` goes into tEXt chunks (provenance)."""
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkIOImage import vtkPNGWriter

    h, w = image.shape[:2]
    data = vtkImageData()
    data.SetDimensions(w, h, 1)
    arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(image[::-1]).reshape(-1, image.shape[2]), deep=True)
    data.GetPointData().SetScalars(arr)
    writer = vtkPNGWriter()
    writer.SetInputData(data)
    writer.WriteToMemoryOn()
    for key, value in (text or {}).items():
        writer.AddText(key, value)
    writer.Write()
    return numpy_support.vtk_to_numpy(writer.GetResult()).tobytes()


def write_png(image: np.ndarray, path: Path, text: dict[str, str] | None = None) -> None:
    """PNG written atomically (temporary file, then rename)."""
    atomic_write_bytes(path, [png_bytes(image, text)])


def textured(mesh: Mesh, uv: np.ndarray, face_uv: np.ndarray, image: np.ndarray):
    """A pyvista mesh and texture of `mesh` with per-corner UVs and an RGB `image` (row 0 at v = 1)."""
    import pyvista as pv

    keep, faces, uv_v = split_at_uv_seams(mesh.faces, uv, face_uv)
    poly = to_pyvista(Mesh(mesh.vertices[keep], faces), normals=False)
    poly.active_texture_coordinates = uv_v.astype(np.float32)
    return poly, pv.Texture(np.ascontiguousarray(image))  # pyvista takes row 0 as the top (v = 1)


def head_meshes(recon: Mesh, texture: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                parts: list[tuple[Mesh, np.ndarray]] = ()) -> list[tuple[Any, Any, float]]:  # fmt: skip
    """The head for :func:`add_meshes`: in skin colour, or with `texture` ((uv, face_uv, image)); and its `parts`
    ((mesh, RGB per vertex): the eyes, the mouth's inside)."""
    meshes = [(*textured(recon, *texture), 1.0)] if texture is not None else [(to_pyvista(recon, normals=False),
                                                                                 SKIN_RGB, 1.0)]  # fmt: skip
    for mesh, rgb in parts:
        part = to_pyvista(mesh, normals=False)
        part.point_data["RGB"] = rgb
        meshes.append((part, "RGB", 1.0))
    return meshes


def add_meshes(plotter, meshes: list[tuple[Any, Any, float]]) -> None:
    """Add (mesh, colour, opacity) triples: colour an RGB tuple, a point-data name of per-vertex RGB, or a
    texture."""
    for mesh, colour, opacity in meshes:
        if isinstance(colour, str):
            plotter.add_mesh(mesh, scalars=colour, rgb=True, smooth_shading=True, specular=0.3)
        elif isinstance(colour, tuple):
            plotter.add_mesh(mesh, color=colour, opacity=opacity, smooth_shading=True, specular=0.15)
        else:
            plotter.add_mesh(mesh, texture=colour, smooth_shading=True, specular=0.1)


def render_reconstruction(
    recon: Mesh, skull: Mesh, true_skin: Mesh | None, path: str | Path, *, title: str = "", window_size=(1400, 1300),
    provenance: dict[str, str] | None = None, texture: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    parts: list[tuple[Mesh, np.ndarray]] = (),
) -> Path:
    """2 × 2 panel: the reconstruction front and left (in colour with `texture`, (uv, face_uv, image), and its
    `parts`, (mesh, RGB per vertex): the eyes, the mouth's inside); over the skull (front); over the true skin
    (left)."""
    path = Path(path)
    with panels((2, 2), window_size) as plotter:
        recon_pv, skull_pv = to_pyvista(recon, normals=False), to_pyvista(skull, normals=False)
        truth_pv = to_pyvista(true_skin, normals=False) if true_skin is not None else None
        centre, radius = centre_radius(recon)
        coloured = head_meshes(recon, texture, parts)
        views = [
            ((0, 0), "front", "reconstruction", coloured),
            ((0, 1), "left", "reconstruction", coloured),
            ((1, 0), "front", "over the skull", [(skull_pv, BONE_RGB, 1.0), (recon_pv, SKIN_RGB, 0.4)]),
        ]
        if truth_pv is not None:
            views.append(((1, 1), "left", "over the true skin (blue)",
                           [(truth_pv, (0.35, 0.55, 0.95), 1.0), (recon_pv, SKIN_RGB, 0.55)]))  # fmt: skip
        for (r, c), view, label, meshes in views:
            plotter.subplot(r, c)
            plotter.set_background("#1d232b")
            add_meshes(plotter, meshes)
            plotter.add_text(f"{title}  {label}".strip(), font_size=10, color="white")
            set_view(plotter, centre, radius * 0.8, view)
        image = plotter.screenshot(return_img=True)
    write_png(image, path, provenance)
    return path


def render_landmarks(
    skull: Mesh, landmarks, path: str | Path, *, title: str = "", confidence: dict[str, float] | None = None,
    frame=None, scalars: np.ndarray | None = None, window_size=(1600, 820), provenance: dict[str, str] | None = None,
) -> Path:
    """Labelled front and side views of skull landmarks (a LandmarkSet), coloured by confidence when given.

    `frame` (a head frame) turns the cameras to the head's own front and left, so a tilted head is seen square.
    Undefined landmarks are listed in the corner instead of drawn.
    """
    import pyvista as pv

    path = Path(path)
    with panels((1, 2), window_size) as plotter:
        skull_pv = to_pyvista(skull, normals=False)
        if scalars is not None:
            skull_pv.point_data["part"] = scalars
        defined = [i for i, s in enumerate(landmarks.status) if s != "undefined"]
        missing = [landmarks.names[i] for i, s in enumerate(landmarks.status) if s == "undefined"]
        pts = landmarks.points_lps[defined].reshape(-1, 3)
        labels = [landmarks.names[i] for i in defined]
        conf = np.array([confidence.get(n, 1.0) for n in labels]) if confidence else None
        centre, radius = centre_radius(skull)
        if len(pts):
            centre = 0.5 * (centre + pts.mean(0))
        if frame is not None:
            views = {"front": (frame.anterior, frame.superior), "left": (frame.left, frame.superior)}
        else:
            views = {k: VIEWS[k] for k in ("front", "left")}
        for col, (view, camera) in enumerate(views.items()):
            plotter.subplot(0, col)
            plotter.set_background("#1d232b")
            kw = {"scalars": "part", "cmap": ["#f2ebd1", "#d9c48c"], "show_scalar_bar": False} if scalars is not None \
                else {"color": BONE_RGB}
            plotter.add_mesh(skull_pv, smooth_shading=True, specular=0.2, **kw)
            # Only the landmarks on the camera's side (and the midline) are labelled; the others hide behind bone.
            facing = (pts - centre) @ np.asarray(camera[0], float) > (-25.0 if view == "front" else -5.0)
            if facing.any():
                cloud = pv.PolyData(pts[facing])
                if conf is not None:
                    cloud.point_data["confidence"] = conf[facing]
                    bar = {"title": "confidence", "color": "white", "vertical": True, "position_x": 0.88,
                           "position_y": 0.25, "height": 0.5, "width": 0.06}  # fmt: skip
                    plotter.add_mesh(cloud, scalars="confidence", cmap="RdYlGn", clim=(0, 1), point_size=12,
                                     render_points_as_spheres=True, show_scalar_bar=col == 1,
                                     scalar_bar_args=bar)  # fmt: skip
                else:
                    plotter.add_mesh(cloud, color="#e8463a", point_size=12, render_points_as_spheres=True)
                plotter.add_point_labels(pts[facing], [t for t, f in zip(labels, facing, strict=True) if f],
                                         font_size=11, point_size=1, shape_opacity=0.55, text_color="white",
                                         always_visible=True)  # fmt: skip
            text = f"{title}  {view}".strip()
            if missing and col == 0:
                text += "\nundefined (not in the scan): " + ", ".join(missing)
            plotter.add_text(text, font_size=10, color="white")
            set_view(plotter, centre, radius * 0.85, camera)
        image = plotter.screenshot(return_img=True)
    write_png(image, path, provenance)
    return path
