"""Triangle meshes in the core: (V, 3) LPS mm vertices and (F, 3) faces, with binary PLY input/output."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from .errors import VolumeError
from .files import atomic_write_bytes


@dataclass(eq=False)
class Mesh:
    """A triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) ndarray of float64
        Positions in LPS mm (the CT's patient frame).
    faces : (F, 3) ndarray of int64
        Counter-clockwise seen from outside, so face normals point outwards.
    """

    vertices: np.ndarray
    faces: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError(f"`faces` index vertices 0..{len(self.vertices) - 1}, got {self.faces.max()}")

    @property
    def n_triangles(self) -> int:
        return int(self.faces.shape[0])

    def sha256(self) -> str:
        """SHA-256 of the positions (float64) and triangles (int64) as held: what identifies the surface a result
        was computed on (a PLY's float32 rounding makes another surface)."""
        digest = hashlib.sha256(self.vertices.tobytes())
        digest.update(self.faces.tobytes())
        return digest.hexdigest()

    def face_normals(self, *, unit: bool = True) -> np.ndarray:
        """(F, 3) face normals (area-weighted, i.e. twice the area, when `unit` is false)."""
        v = self.vertices
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        if unit:
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return n

    def vertex_normals(self) -> np.ndarray:
        """(V, 3) unit vertex normals: area-weighted mean of the adjacent face normals."""
        fn, n = self.face_normals(unit=False), len(self.vertices)
        idx = self.faces.ravel()
        vn = np.stack([np.bincount(idx, np.repeat(fn[:, k], 3), minlength=n) for k in range(3)], axis=1)
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)

    def vertex_areas(self) -> np.ndarray:
        """(V,) one third of the area (mm²) of the triangles around each vertex; they sum to :meth:`area`."""
        a = 0.5 * np.linalg.norm(self.face_normals(unit=False), axis=1)
        out = np.zeros(len(self.vertices))
        for c in range(3):
            np.add.at(out, self.faces[:, c], a / 3.0)
        return out

    def area(self) -> float:
        """Surface area in mm²."""
        return float(0.5 * np.linalg.norm(self.face_normals(unit=False), axis=1).sum())

    def face_regions(self) -> np.ndarray:
        """(F,) connected-piece id per triangle (pieces share vertices), 0 = largest by triangle count."""
        if self.n_triangles == 0:
            return np.zeros(0, np.int64)
        f = self.faces
        rows = np.concatenate([f[:, 0], f[:, 1]])
        cols = np.concatenate([f[:, 1], f[:, 2]])
        graph = sparse.coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(len(self.vertices),) * 2)
        _, vertex_label = csgraph.connected_components(graph, directed=False)
        face_label = vertex_label[f[:, 0]]
        sizes = np.bincount(face_label)
        rank = np.empty_like(sizes)
        rank[np.argsort(-sizes, kind="stable")] = np.arange(sizes.size)
        return rank[face_label]

    def submesh(self, face_mask: np.ndarray) -> Mesh:
        """The triangles selected by `face_mask` (bool (F,)) with unused vertices dropped."""
        faces = self.faces[face_mask]
        used = np.unique(faces)
        remap = np.full(len(self.vertices), -1, np.int64)
        remap[used] = np.arange(used.size)
        return Mesh(self.vertices[used], remap[faces], dict(self.info))

    @staticmethod
    def joined(meshes: list[Mesh]) -> Mesh:
        """The `meshes` as one (their vertices in order, each one's triangles renumbered after the ones before)."""
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
        return Mesh(np.vstack([m.vertices for m in meshes]),
                    np.vstack([m.faces + offsets[k] for k, m in enumerate(meshes)]))  # fmt: skip


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def split_at_uv_seams(faces: np.ndarray, uv: np.ndarray, face_uv: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-corner texture coordinates (``face_uv`` indexes ``uv``) as per-vertex ones, as glTF and VTK need them:
    a vertex is split where its corners have different UVs. Returns (the original vertex of each new vertex, the
    triangles in new vertices, the UV of each new vertex)."""
    pairs = np.stack([np.asarray(faces).ravel(), np.asarray(face_uv).ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return unique[:, 0], inverse.reshape(np.shape(faces)), np.asarray(uv)[unique[:, 1]]


def write_ply(mesh: Mesh, path: str | Path, **options: Any) -> None:
    """Write :func:`ply_bytes` of `mesh` to `path` atomically (temporary file, then rename)."""
    atomic_write_bytes(path, ply_bytes(mesh, **options))


def ply_bytes(
    mesh: Mesh,
    *,
    comments: list[str] | tuple[str, ...] = (),
    vertex_scalars: dict[str, np.ndarray] | None = None,
    vertex_colors: np.ndarray | None = None,
    double: bool = False,
) -> list[bytes]:
    """A binary little-endian PLY with float32 positions and normals (LPS mm, stated in a comment), as chunks.

    `vertex_scalars` adds float32 per-vertex properties; `vertex_colors` a (V, 3) uint8 ``red green blue``.
    `double` writes the positions as float64 (``property double x``), so the mesh reads back exactly (a case
    folder does this; MeshLab, VTK and 3D Slicer read both).
    """
    normals = mesh.vertex_normals().astype(np.float32)
    pos = "<f8" if double else "<f4"
    fields = [("x", pos), ("y", pos), ("z", pos), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    scalars = dict(vertex_scalars or {})
    fields += [(name, "<f4") for name in scalars]
    if vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(mesh.vertices), dtype=fields)
    for c, name in enumerate("xyz"):
        vert[name] = mesh.vertices[:, c]
        vert["n" + name] = normals[:, c]
    for name, values in scalars.items():
        vert[name] = values
    if vertex_colors is not None:
        for c, name in enumerate(("red", "green", "blue")):
            vert[name] = vertex_colors[:, c]
    face = np.empty(mesh.n_triangles, dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = mesh.faces
    ply_type = {"u1": "uchar", "<f4": "float", "<f8": "double"}
    lines = ["ply", "format binary_little_endian 1.0", "comment frame LPS, units mm"]
    lines += [f"comment {c}".replace("\n", " ") for c in comments]
    lines.append(f"element vertex {len(vert)}")
    lines += [f"property {ply_type[dt]} {name}" for name, dt in fields]
    lines += [f"element face {len(face)}", "property list uchar int vertex_indices", "end_header"]
    # PLY headers are ASCII: other characters in a comment (a file name such as Schädel_頭.mha) are escaped.
    header = ("\n".join(lines) + "\n").encode("ascii", "backslashreplace")
    return [header, vert.tobytes(), face.tobytes()]


def read_ply(path: str | Path) -> Mesh:
    """Read a binary little-endian or ASCII triangle PLY (as written by :func:`write_ply`, MeshLab, VTK)."""
    columns, faces = _read_ply(Path(path))
    return Mesh(np.stack([columns[c] for c in "xyz"], axis=1).astype(np.float64), faces)


def read_ply_vertex_property(path: str | Path, name: str) -> np.ndarray | None:
    """One per-vertex property of a PLY (e.g. ``depth_sd_mm``, as :func:`write_ply` writes it), or None when the
    file has no such property."""
    columns, _ = _read_ply(Path(path))
    return None if name not in columns else np.asarray(columns[name], dtype=float)


def read_ply_colours(path: str | Path) -> np.ndarray | None:
    """A PLY's per-vertex ``red green blue`` as (V, 3) uint8, or None when it has none."""
    columns, _ = _read_ply(Path(path))
    if not {"red", "green", "blue"} <= set(columns):
        return None
    return np.column_stack([columns[c] for c in ("red", "green", "blue")]).astype(np.uint8)


def _read_ply(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The vertex properties (name -> column) and the triangles of a PLY."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise VolumeError(path, f"cannot read mesh: {exc.strerror}") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise VolumeError(path, "not a PLY file (no 'ply' magic or no end_header)")
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property" and elements:
            elements[-1][2].append(tok[1:])
    if fmt not in ("binary_little_endian", "ascii"):
        raise VolumeError(path, f"PLY format {fmt!r} is not supported (binary_little_endian or ascii)")
    vertices = faces = None
    try:
        if fmt == "ascii":
            rows = data[body_start:].decode("ascii").split("\n")
            pos = 0
            for name, count, props in elements:
                block = rows[pos : pos + count]
                pos += count
                if name == "vertex":
                    arr = np.array([r.split() for r in block], dtype=float)
                    vertices = {p[-1]: arr[:, k] for k, p in enumerate(props)}
                elif name == "face":
                    faces = np.array([r.split()[1:4] for r in block], dtype=np.int64)
        else:
            offset = body_start
            for name, count, props in elements:
                if props and props[0][0] == "list":
                    cnt_t, idx_t = _PLY_TYPES[props[0][1]], _PLY_TYPES[props[0][2]]
                    dt = np.dtype([("n", cnt_t), ("idx", "<" + idx_t, (3,))])
                    arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
                    if count and np.any(arr["n"] != 3):
                        raise VolumeError(path, "PLY faces must all be triangles")
                    if name == "face":
                        faces = arr["idx"].astype(np.int64)
                else:
                    dt = np.dtype([(p[-1], "<" + _PLY_TYPES[p[0]]) for p in props])
                    arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
                    if name == "vertex":
                        vertices = {p[-1]: arr[p[-1]] for p in props}
                offset += dt.itemsize * count
    except (ValueError, KeyError, IndexError) as exc:
        raise VolumeError(path, f"truncated or malformed PLY ({exc})") from None
    if vertices is None or faces is None:
        raise VolumeError(path, "PLY has no vertex or face element")
    if not all(c in vertices for c in "xyz"):
        raise VolumeError(path, "truncated or malformed PLY ('x', 'y' or 'z' missing)")
    return vertices, faces
