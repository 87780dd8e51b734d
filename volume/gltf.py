"""Binary glTF 2.0 (``.glb``) of textured triangle meshes with morph targets, written with pygltflib.

glTF has +Y up, metres, and the asset facing +Z; the meshes here are LPS millimetres, so a point (L, P, S) is
written as (L, S, -P) / 1000 (a rotation, handedness kept: the face, towards -P, looks along +Z), about a given
centre so that a viewer opens the head in front of it. Each mesh is one node with its name, made of one
primitive or more (each its own material: the skin and the mouth's inside behind it); per-corner texture
coordinates are turned into glTF's per-vertex ones by splitting vertices at UV seams; morph targets (POSITION
displacements) carry names in ``mesh.extras.targetNames``, as Blender, three.js and Babylon read them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .files import atomic_write_bytes
from .mesh import Mesh, split_at_uv_seams

__all__ = ["GltfMesh", "to_gltf_frame", "write_glb"]

_LPS_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) / 1000.0


@dataclass
class GltfMesh:
    """One named mesh: LPS mm vertices, triangles, optional per-corner UVs (``face_uv`` indexes ``uv``), an
    optional texture (a PNG, row 0 at v = 1), per-vertex colours or a flat colour, and morph targets
    (name -> (V, 3) mm)."""

    name: str
    mesh: Mesh
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    texture_png: bytes | None = None
    colour: tuple[float, float, float] = (0.8, 0.8, 0.8)
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    vertex_colours: np.ndarray | None = None  # (V, 3) uint8 RGB, multiplied with the colour
    #: Further primitives of this mesh (each names its material; glTF has them carry the same morph targets).
    parts: list[GltfMesh] = field(default_factory=list)


def to_gltf_frame(points_lps: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """LPS mm -> glTF metres about `centre` (for vectors pass a zero centre)."""
    return (np.asarray(points_lps, float) - centre) @ _LPS_TO_GLTF.T


def _split_at_seams(m: GltfMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertex index per glTF vertex, triangles in glTF vertices, UVs per glTF vertex or None)."""
    if m.uv is None or m.face_uv is None:
        return np.arange(len(m.mesh.vertices)), m.mesh.faces, None
    return split_at_uv_seams(m.mesh.faces, m.uv, m.face_uv)


def write_glb(path: str | Path, meshes: list[GltfMesh], *, centre: np.ndarray, extras: dict[str, Any]) -> None:
    """Write `meshes` as one glb scene (atomically: a temporary file, then renamed); `extras` (provenance) goes
    into the asset's extras."""
    import pygltflib as g

    blob = bytearray()
    views: list[g.BufferView] = []
    accessors: list[g.Accessor] = []

    def view(raw: bytes, target: int | None = None) -> int:
        while len(blob) % 4:  # glTF aligns each view on 4 bytes
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw), target=target))
        blob.extend(raw)
        return len(views) - 1

    def add(data: np.ndarray, kind: str, component: int, target: int | None, minmax: bool = False) -> int:
        acc = g.Accessor(bufferView=view(np.ascontiguousarray(data).tobytes(), target), componentType=component,
                         count=len(data), type=kind)  # fmt: skip
        if minmax:
            acc.min, acc.max = data.min(0).tolist(), data.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    materials, textures, images = [], [], []

    def primitive(m: GltfMesh) -> g.Primitive:
        keep, tris, uv = _split_at_seams(m)
        pos = to_gltf_frame(m.mesh.vertices[keep], centre).astype(np.float32)
        nrm = (m.mesh.vertex_normals()[keep] @ _LPS_TO_GLTF.T * 1000.0).astype(np.float32)
        attrs = g.Attributes(POSITION=add(pos, g.VEC3, g.FLOAT, g.ARRAY_BUFFER, minmax=True),
                             NORMAL=add(nrm, g.VEC3, g.FLOAT, g.ARRAY_BUFFER))  # fmt: skip
        if m.vertex_colours is not None:
            attrs.COLOR_0 = add((np.asarray(m.vertex_colours)[keep] / 255.0).astype(np.float32), g.VEC3, g.FLOAT,
                                g.ARRAY_BUFFER)  # fmt: skip
        pbr = g.PbrMetallicRoughness(baseColorFactor=[*m.colour, 1.0], metallicFactor=0.0, roughnessFactor=0.7)
        if uv is not None and m.texture_png is not None:
            # glTF's v runs down the image: v' = 1 - v.
            attrs.TEXCOORD_0 = add(np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]).astype(np.float32), g.VEC2, g.FLOAT,
                                   g.ARRAY_BUFFER)  # fmt: skip
            images.append(g.Image(bufferView=view(m.texture_png), mimeType="image/png", name=f"{m.name}_texture"))
            textures.append(g.Texture(source=len(images) - 1))
            pbr.baseColorTexture = g.TextureInfo(index=len(textures) - 1)
            pbr.baseColorFactor = [1.0, 1.0, 1.0, 1.0]
        materials.append(g.Material(name=m.name, pbrMetallicRoughness=pbr, doubleSided=False))
        targets = [{"POSITION": add((np.asarray(d)[keep] @ _LPS_TO_GLTF.T).astype(np.float32), g.VEC3, g.FLOAT,
                                    g.ARRAY_BUFFER, minmax=True)} for d in m.targets.values()]  # fmt: skip
        return g.Primitive(attributes=attrs, indices=add(tris.astype(np.uint32).ravel(), g.SCALAR, g.UNSIGNED_INT,
                                                         g.ELEMENT_ARRAY_BUFFER),
                           material=len(materials) - 1, targets=targets or None)  # fmt: skip

    gl_meshes, nodes = [], []
    for m in meshes:
        if any(list(p.targets) != list(m.targets) for p in m.parts):
            raise ValueError(f"mesh {m.name}: its parts must carry its morph targets ({list(m.targets)})")
        gl_meshes.append(g.Mesh(name=m.name, primitives=[primitive(p) for p in (m, *m.parts)],
                                weights=[0.0] * len(m.targets) or None,
                                extras={"targetNames": list(m.targets)} if m.targets else {}))  # fmt: skip
        nodes.append(g.Node(name=m.name, mesh=len(gl_meshes) - 1))
    gltf = g.GLTF2(asset=g.Asset(generator="facerecon (pygltflib)", version="2.0", extras=extras),
                   scene=0, scenes=[g.Scene(name="reconstruction", nodes=list(range(len(nodes))))], nodes=nodes,
                   meshes=gl_meshes, materials=materials, textures=textures, images=images,
                   samplers=[g.Sampler()] if textures else [], accessors=accessors, bufferViews=views,
                   buffers=[g.Buffer(byteLength=len(blob))])  # fmt: skip
    for t in gltf.textures:
        t.sampler = 0
    gltf.set_binary_blob(bytes(blob))
    atomic_write_bytes(Path(path), [b"".join(gltf.save_to_bytes())])
