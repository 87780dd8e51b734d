"""Eyeballs in this skull's orbits, for the pictures and the textured export.

Where the eye sits (Stephan 2002; Stephan, Huang & Davidson 2009): not centred in the orbital opening, as the
older facial-approximation guideline has it, but 1.4 mm above and 2.3 mm lateral to the opening's centre (medians
over 13 cadavers), and its cornea projects about 16 mm in front of the lateral orbital rim (the exophthalmometer's
figure for living adults, which the cadavers matched; the old tangent from the upper to the lower rim sets it ~4
mm too deep). The opening's centre is the mean of the four margin landmarks (sci above, or below, en medially, ex
laterally); "in front" and "above" are the head frame's anterior and superior axes. The globe is a sphere of
EYE_RADIUS_MM whose front point is the corneal apex, its iris and pupil painted as vertex colours.

The eye's opening between the lids is wider than the globe seen from the front (a palpebral fissure of ~30 mm
over a 24 mm globe: Farkas 1994): at the inner corner the caruncle and the conjunctiva's fold fill the gap, and
at both corners the lids turn back into the socket. The template's lids end at an open edge there, so each eye
gets a socket (:func:`with_sockets`): a sheet from the lid's edge in to a ring just inside the globe, closed at
the globe's centre, the caruncle's pink at the inner corner and the conjunctiva's near-white elsewhere: where
the globe lies in front it is hidden, at the corners it is what one sees instead of the inside of the head.

References
----------
Farkas LG (1994). Anthropometry of the Head and Face, 2nd ed. Raven Press (palpebral fissure en-ex ~30 mm).
Stephan CN (2002). Facial approximation: globe projection guideline falsified by exophthalmometry literature.
J Forensic Sci 47(4):730-735. https://doi.org/10.1520/JFS15457J
Stephan CN, Huang AJR, Davidson PL (2009). Further evidence on the anatomical placement of the human eyeball for
facial approximation and craniofacial superimposition. J Forensic Sci 54(2):267-269.
https://doi.org/10.1111/j.1556-4029.2008.00982.x
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from facerecon.volume.mesh import Mesh

from .geometry import open_loops
from .landmarks import LandmarkSet

__all__ = ["DEFAULT_IRIS", "Eye", "eye_mesh", "lid_edges", "place_eyes", "socket", "with_sockets"]

EYE_RADIUS_MM = 12.0  # half an adult globe's axial length (~24 mm)
PROJECTION_MM = 16.0  # corneal apex in front of the lateral orbital rim
SUPERIOR_MM, LATERAL_MM = 1.4, 2.3  # the globe's centre from the orbital opening's
IRIS_RADIUS_MM, PUPIL_RADIUS_MM = 6.0, 2.0
DEFAULT_IRIS = (30.0, 0.55, 0.35)  # brown, HSV
SCLERA_RGB = (0.93, 0.92, 0.88)
#: The socket's sheet: the conjunctiva's near-white over the globe's sides, the caruncle's pink within
#: CARUNCLE_MM of the inner corner (fading), each darker by SOCKET_SHADE where it turns in behind the globe; its
#: inner ring SOCKET_INSIDE_MM inside the globe, so that no seam shows where the globe covers it.
CONJUNCTIVA_RGB, CARUNCLE_RGB = (0.90, 0.84, 0.80), (0.85, 0.55, 0.52)
CARUNCLE_MM, SOCKET_SHADE = 5.0, 0.7
SOCKET_INSIDE_MM = 0.5


@dataclass
class Eye:
    side: str  # "L" or "R"
    centre: np.ndarray  # LPS mm
    apex: np.ndarray  # the corneal apex, LPS mm
    mesh: Mesh
    colours: np.ndarray  # (V, 3) uint8


def place_eyes(skull: LandmarkSet, left: np.ndarray, anterior: np.ndarray, superior: np.ndarray,
               iris_hsv: tuple[float, float, float] = DEFAULT_IRIS) -> tuple[list[Eye], list[str]]:  # fmt: skip
    """The eyes this skull's orbit landmarks place (frame axes: the head's left, anterior, superior unit
    vectors in LPS), and notes on an eye that could not be placed (a margin landmark undefined)."""
    eyes, notes = [], []
    for side, lateral in (("L", left), ("R", -left)):
        names = [f"{b}_{side}" for b in ("sci", "or", "en", "ex")]
        missing = [n for n in names if n not in skull]
        if missing:
            notes.append(f"eye {side}: not placed ({', '.join(missing)} undefined)")
            continue
        opening = np.mean([skull[n] for n in names], axis=0)
        apex_depth = float((skull[f"ex_{side}"] - opening) @ anterior) + PROJECTION_MM
        apex = opening + SUPERIOR_MM * superior + LATERAL_MM * lateral + apex_depth * anterior
        centre = apex - EYE_RADIUS_MM * anterior
        mesh, colours = eye_mesh(centre, anterior, superior, iris_hsv)
        eyes.append(Eye(side, centre, apex, mesh, colours))
    return eyes, notes


def eye_mesh(centre: np.ndarray, forward: np.ndarray, up: np.ndarray, iris_hsv: tuple[float, float, float],
             radius: float = EYE_RADIUS_MM, rings: int = 24,
             segments: int = 36) -> tuple[Mesh, np.ndarray]:  # fmt: skip
    """A globe: a sphere with its pole along `forward`, outward triangles, and per-vertex colours (sclera, iris
    within IRIS_RADIUS_MM of the axis on the front, pupil within PUPIL_RADIUS_MM)."""
    forward = forward / np.linalg.norm(forward)
    side = np.cross(up, forward)
    side /= np.linalg.norm(side)
    up2 = np.cross(forward, side)
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]  # from the front pole, the poles themselves added apart
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    local = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    local = np.vstack([[0.0, 0.0, 1.0], local, [0.0, 0.0, -1.0]])
    verts = centre + radius * (local[:, :1] * side + local[:, 1:2] * up2 + local[:, 2:] * forward)
    faces = []
    ring = lambda i, j: 1 + i * segments + (j % segments)  # noqa: E731
    for j in range(segments):
        faces.append([0, ring(0, j), ring(0, j + 1)])
        faces.append([len(verts) - 1, ring(rings - 2, j + 1), ring(rings - 2, j)])
    for i in range(rings - 2):
        for j in range(segments):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces += [[a, c, b], [b, c, d]]
    mesh = Mesh(verts, np.array(faces, np.int64))
    off_axis = radius * np.linalg.norm(local[:, :2], axis=1)
    front = local[:, 2] > 0
    rgb = np.tile(SCLERA_RGB, (len(verts), 1))
    rgb[front & (off_axis < IRIS_RADIUS_MM)] = colorsys.hsv_to_rgb(iris_hsv[0] / 360.0, iris_hsv[1], iris_hsv[2])
    rgb[front & (off_axis < PUPIL_RADIUS_MM)] = (0.03, 0.03, 0.03)
    return mesh, np.round(rgb * 255).astype(np.uint8)


def lid_edges(faces: np.ndarray, lids: np.ndarray) -> list[np.ndarray]:
    """The open edges of a head mesh that run through its eyelids (`lids`: per vertex), each as an ordered loop
    of vertex ids: the template's eye openings."""
    return open_loops(faces, lids)


def socket(eye: Eye, edge: np.ndarray, medial: np.ndarray) -> tuple[Mesh, np.ndarray]:
    """The socket behind one eye opening (`edge`: (K, 3) the lid edge's points in order; `medial`: the unit
    direction towards the midline): a strip from the edge to the same points pulled radially to SOCKET_INSIDE_MM
    inside the globe, and a fan closing it at the globe's centre; per-vertex colours (see CONJUNCTIVA_RGB)."""
    radius = float(np.linalg.norm(eye.mesh.vertices[0] - eye.centre))
    out = edge - eye.centre
    inner = eye.centre + (radius - SOCKET_INSIDE_MM) * out / np.linalg.norm(out, axis=1)[:, None]
    k = len(edge)
    verts = np.vstack([edge, inner, eye.centre[None]])
    i, j = np.arange(k), (np.arange(k) + 1) % k
    faces = np.vstack([np.column_stack([i, j, k + i]), np.column_stack([j, k + j, k + i]),
                       np.column_stack([k + i, k + j, np.full(k, 2 * k)])])  # fmt: skip
    gaze = (eye.apex - eye.centre) / np.linalg.norm(eye.apex - eye.centre)
    mesh = Mesh(verts, faces)
    if np.sum(mesh.face_normals()[: 2 * k] @ gaze) < 0:  # face the viewer, as the globe's outside does
        mesh = Mesh(verts, faces[:, ::-1].copy())
    towards = edge @ medial
    w = np.clip(1.0 - (towards.max() - towards) / CARUNCLE_MM, 0.0, 1.0)[:, None]
    rim = (1.0 - w) * np.array(CONJUNCTIVA_RGB) + w * np.array(CARUNCLE_RGB)
    rgb = np.vstack([rim, SOCKET_SHADE * rim, [SOCKET_SHADE * np.array(CONJUNCTIVA_RGB)]])
    return mesh, np.round(rgb * 255).astype(np.uint8)


def with_sockets(eyes: list[Eye], vertices: np.ndarray, edges: list[np.ndarray], left: np.ndarray) -> list[Eye]:
    """`eyes` each with the socket (:func:`socket`) of the lid edge nearest it on the head `vertices` (template
    order; `edges` from :func:`lid_edges`; `left`: the head's left, unit), joined to its globe's mesh after the
    globe's vertices."""
    done = []
    for eye in eyes:
        if not edges:
            done.append(eye)
            continue
        edge = min(edges, key=lambda e: float(np.linalg.norm(vertices[e].mean(0) - eye.centre)))
        mesh, rgb = socket(eye, vertices[edge], -left if eye.side == "L" else left)
        n = len(eye.mesh.vertices)
        joined = Mesh(np.vstack([eye.mesh.vertices, mesh.vertices]), np.vstack([eye.mesh.faces, mesh.faces + n]))
        done.append(Eye(eye.side, eye.centre, eye.apex, joined, np.vstack([eye.colours, rgb])))
    return done
