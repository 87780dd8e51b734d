"""The mouth's inside, for the pictures and the textured export.

The template's skin ends at the lips: its mouth is an open edge where the lips' mucosa turns in. With the lips
apart (a smile, surprise, disgust) one would look through it at the inside of the back of the head. A real mouth
shows, between the lips, the vestibule and the oral cavity: red mucosa near the lips, darker further in, near
black towards the throat. The head gets that as a cavity (:func:`cavity`): a bag from the lips' edge back
MOUTH_DEPTH_MM into the head, narrowing to MOUTH_BACK of the opening's size (so that it stays within the cheeks
and the chin), closed behind; the rim in the lip colour, fading to the throat's dark. It is built on each posed
head from that head's own lip edge, so it opens as the jaw and the lips move. No teeth: the template's teeth are
not this skull's (the bundled sample's maxilla has none), and a forensic artist shows none rather than the
wrong ones.
"""

from __future__ import annotations

import numpy as np

from facerecon.volume.mesh import Mesh

from .geometry import open_loops

__all__ = ["MOUTH_DEPTH_MM", "cavity", "mouth_edge"]

MOUTH_DEPTH_MM = 30.0  # behind the lips' edge: the vestibule and the front of the oral cavity
MOUTH_BACK = 0.55  # the cavity's last ring, as a share of the opening's size
MOUTH_RINGS = 6
CLOSE_MM = 4.0  # the fan's point, behind the last ring's centre
#: The mucosa a ring in (the lip colour, darker), and the throat's near black reached at THROAT_AT of the depth.
MUCOSA_SHADE, THROAT_RGB, THROAT_AT = 0.75, (0.09, 0.03, 0.03), 0.6


def mouth_edge(faces: np.ndarray, lips: np.ndarray) -> np.ndarray | None:
    """The head mesh's open edge through its lips (`lips`: per vertex), as an ordered loop of vertex ids; None
    if the mesh has no such edge (a head with its mouth closed over)."""
    loops = open_loops(faces, lips)
    return max(loops, key=len) if loops else None


def cavity(edge: np.ndarray, anterior: np.ndarray, lip_rgb: tuple[float, float, float]) -> tuple[Mesh, np.ndarray]:
    """The mouth's inside behind the lips' edge (`edge`: (K, 3) its points in order, LPS mm; `anterior`: the
    head's forward unit vector): MOUTH_RINGS rings, each further back (fast at first, so that the wall turns
    in at the lips) and narrower about the opening's centre, and a fan closing the last; triangles facing in,
    towards whoever looks through the lips. Per-vertex colours (uint8): `lip_rgb` (0-1) at the edge, the
    mucosa, then the throat's dark."""
    edge = np.asarray(edge, float)
    anterior = np.asarray(anterior, float) / np.linalg.norm(anterior)
    k, centre = len(edge), edge.mean(0)
    s = np.arange(MOUTH_RINGS + 1) / MOUTH_RINGS
    back = MOUTH_DEPTH_MM * np.sin(0.5 * np.pi * s)
    size = 1.0 - (1.0 - MOUTH_BACK) * s
    rings = centre + size[:, None, None] * (edge - centre) - back[:, None, None] * anterior
    end = centre - (MOUTH_DEPTH_MM + CLOSE_MM) * anterior
    verts = np.vstack([rings.reshape(-1, 3), end[None]])
    i, j = np.arange(k), (np.arange(k) + 1) % k
    faces = [np.vstack([np.column_stack([a + i, a + j, a + k + i]), np.column_stack([a + j, a + k + j, a + k + i])])
             for a in range(0, MOUTH_RINGS * k, k)]  # fmt: skip
    faces.append(np.column_stack([MOUTH_RINGS * k + i, MOUTH_RINGS * k + j, np.full(k, len(verts) - 1)]))
    faces = np.vstack(faces)
    mesh = Mesh(verts, faces)
    # Facing in: towards the cavity's axis at each triangle's depth.
    mid = verts[faces].mean(1)
    axis = centre + np.outer((mid - centre) @ anterior, anterior)
    if np.sum(np.einsum("ij,ij->i", mesh.face_normals(), axis - mid)) < 0:
        mesh = Mesh(verts, faces[:, ::-1].copy())
    lip = np.asarray(lip_rgb, float)
    depth = np.r_[np.repeat(s, k), 1.0]
    w = np.clip((depth - 1.0 / MOUTH_RINGS) / (THROAT_AT - 1.0 / MOUTH_RINGS), 0.0, 1.0)[:, None]
    rgb = np.where(depth[:, None] == 0.0, lip, (1.0 - w) * MUCOSA_SHADE * lip + w * np.array(THROAT_RGB))
    return mesh, np.round(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)
