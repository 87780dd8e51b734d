#!/usr/bin/env python
"""Build the reference skull for automatic landmarks in ``resources/skull_atlas/``.

Reads ``../shared/data/skull-template/skull.obj`` ("Skull" by YahooJAPAN, Thingiverse thing:182365, remeshed by
github.com/odedstein/meshes; CC BY 3.0) and the bundled sample with its reference landmarks, and writes

- ``skull_atlas.npz``   vertices (LPS mm), faces, a part label per vertex (0 cranium, 1 mandible),
- ``skull_landmarks.mrk.json``  the 38 catalogue skull landmarks + helper points po_L/R (porions) and cd_L/R
  (condyle tops, the jaw hinge), 3D Slicer markups,
- ``guides.json``       the hint-guide points,
- ``atlas.json``        version, source hashes and every step below; ``CREDIT.md`` / ``LICENSE``.

Steps:

1. Axes: the source has y up and +z anterior; LPS = (x, -z, y). Scale: x 15.5 to millimetres, chosen so that the
   similarity fit to the sample skull comes out near 1 (every registration fits its own scale anyway).
2. Decimated to 40 000 triangles (fast-simplification, as the CT surfaces).
3. Mandible (the source's mandible is fused to the cranium at the teeth and the joints): the vertices below the
   occlusal plane (z < 44.5 + 0.15 (y + 90) mm, y < 10 mm: lower teeth, body, chin) or in the ramus box
   (-58 < y < 2 mm, 36 < |x| < 58 mm, z < 86 mm), kept where connected to the chin. Chosen on renders of the source
   (the mandible is the darker part in ``docs/skull_atlas/landmarks.png``); the condyle heads above 86 mm stay with
   the cranium (a few mm of bone).
4. Landmarks: the sample skull (``resources/samples/vhf``: extracted with the defaults) is registered by the
   same articulated fit the detector uses (:func:`facerecon.fitting.autolandmarks.register_atlas`); its reference
   landmarks are mapped back through that fit and snapped to this surface, its guides mapped back (not snapped:
   some, like incisal edges, are not on the bone). The porions (helpers for the
   Frankfort horizontal) are the sample's supraglenoid points moved 6 mm back and 6 mm down in its Frankfort frame
   (the reference's sg rule, inverted). The automatic landmarks therefore reproduce the sample's placement
   conventions; on the sample itself the accuracy test is not a held-out test for the points no rule refines.

Usage::

    python scripts/build_skull_atlas.py [--source DIR] [--out DIR] [--docs DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from facerecon.fitting.autolandmarks import atlas_from_reference, register_atlas
from facerecon.fitting.frame import head_frame
from facerecon.fitting.landmarks import LandmarkSet, read_markups, write_markups
from facerecon.fitting.skull_atlas import MANDIBLE, SkullAtlas
from facerecon.volume.files import atomic_write_bytes
from facerecon.volume.io import load_volume
from facerecon.volume.mesh import Mesh
from facerecon.volume.surfaces import decimate, extract_surfaces

ROOT = Path(__file__).resolve().parents[1]
VERSION = "skull-template-1.0"
SCALE = 15.5
TRIANGLES = 40_000
SAMPLE = ROOT / "resources" / "samples" / "vhf"
CREDIT = ('Skull mesh by YahooJAPAN (Thingiverse thing:182365), remeshed version from github.com/odedstein/meshes; '
          'licensed under CC BY 3.0 (https://creativecommons.org/licenses/by/3.0/)')


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_obj(path: Path) -> Mesh:
    v, f = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(c) for c in line.split()[1:4]])
        elif line.startswith("f "):
            f.append([int(t.split("/")[0]) - 1 for t in line.split()[1:4]])
    v = np.array(v)
    return Mesh(np.c_[v[:, 0], -v[:, 2], v[:, 1]] * SCALE, np.array(f))


def mandible_labels(mesh: Mesh) -> np.ndarray:
    x, y, z = mesh.vertices.T
    mand = ((z < 44.5 + 0.15 * (y + 90.0)) & (y < 10.0)) | (
        (z < 86.0) & (y > -58.0) & (y < 2.0) & (np.abs(x) > 36.0) & (np.abs(x) < 58.0))  # fmt: skip
    f = mesh.faces[mand[mesh.faces].all(1)]
    n = len(mesh.vertices)
    g = sparse.coo_matrix((np.ones(3 * len(f)), (f.ravel(), np.roll(f, 1, axis=1).ravel())), shape=(n, n))
    _, lab = csgraph.connected_components(g, directed=False)
    chin = int(np.argmin(z))
    return (mand & (lab == lab[chin])).astype(np.uint8)


def condyles(mesh: Mesh, part: np.ndarray) -> dict[str, np.ndarray]:
    out = {}
    for side, s in (("L", 1.0), ("R", -1.0)):
        idx = np.nonzero((part == MANDIBLE) & (s * mesh.vertices[:, 0] > 30.0))[0]
        out[f"cd_{side}"] = mesh.vertices[idx[np.argmax(mesh.vertices[idx, 2])]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", type=Path, default=ROOT.parent / "shared" / "data" / "skull-template")
    ap.add_argument("--out", type=Path, default=ROOT / "resources" / "skull_atlas")
    ap.add_argument("--docs", type=Path, help="also render the parts and landmarks (needs pyvista)")
    args = ap.parse_args(argv)
    src = args.source / "skull.obj"
    if not src.is_file():
        print(f"{src}: not found (the skull template of ../shared/data)", file=sys.stderr)
        return 2
    mesh = decimate(read_obj(src), TRIANGLES)
    part = mandible_labels(mesh)
    cd = condyles(mesh, part)
    bare = SkullAtlas(mesh, part, LandmarkSet(list(cd), np.array(list(cd.values()))))

    volume = load_volume(SAMPLE / "vhf_head_1mm.mha")
    skull = extract_surfaces(volume).skull
    reg = register_atlas(bare, skull)
    ref = read_markups(SAMPLE / "skull_landmarks.mrk.json")
    guides_doc = json.loads((SAMPLE / "guides.json").read_text())
    frame = head_frame(ref)
    porions = {f"po_{side}": ref[f"sg_{side}"] - 6.0 * frame.anterior - 6.0 * frame.superior for side in "LR"}
    with_porions = LandmarkSet([*ref.names, *porions], np.vstack([ref.points_lps, *porions.values()]))
    landmarks = atlas_from_reference(bare, skull, with_porions, registration=reg).landmarks
    guides = {k: reg.inverse(np.asarray(v, float)[None], bare.part_of(k))[0].round(4).tolist()
              for k, v in guides_doc["points"].items()}  # fmt: skip

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=mesh.vertices.astype(np.float32), faces=mesh.faces.astype(np.int32), part=part)
    atomic_write_bytes(out / "skull_atlas.npz", [buf.getvalue()])
    prov = {"tool": "scripts/build_skull_atlas.py", "version": VERSION}
    write_markups(landmarks, out / "skull_landmarks.mrk.json", name="reference skull landmarks", provenance=prov)
    guides_out = {"frame": "LPS", "units": "mm", "points": guides, "source": "the sample's guides.json, mapped"}
    atomic_write_bytes(out / "guides.json", [json.dumps(guides_out, indent=1).encode()])
    info = {
        "name": "facerecon reference skull (automatic landmarks)",
        "version": VERSION,
        "frame": "LPS",
        "units": "mm (approximate: x 15.5 from the source's units; registrations fit their own scale)",
        "counts": {"vertices": len(mesh.vertices), "faces": mesh.n_triangles,
                   "mandible_vertices": int(part.sum())},  # fmt: skip
        "source": {"name": "Skull (YahooJAPAN, Thingiverse thing:182365), remeshed (odedstein/meshes)",
                   "license": "CC BY 3.0", "credit": CREDIT, "sha256": {"skull.obj": sha256(src)}},  # fmt: skip
        "landmarks_from": {"sample": "resources/samples/vhf", "sha256": {
            "skull_landmarks.mrk.json": sha256(SAMPLE / "skull_landmarks.mrk.json"),
            "guides.json": sha256(SAMPLE / "guides.json"), "vhf_head_1mm.mha": sha256(SAMPLE / "vhf_head_1mm.mha")},
            "registration": reg.info},
        "steps": __doc__.split("Steps:")[1].split("Usage::")[0].strip(),
    }  # fmt: skip
    atomic_write_bytes(out / "atlas.json", [json.dumps(info, indent=1).encode()])
    atomic_write_bytes(out / "CREDIT.md", [(
        "# Reference skull\n\n"
        f"`skull_atlas.npz`, `skull_landmarks.mrk.json` and `guides.json` are derived from: {CREDIT}.\n\n"
        "Changes: axes converted to LPS and scaled to approximate millimetres, decimated to 40 000 triangles, "
        "cranium and mandible labelled, landmarks, helper points and guides added (see `atlas.json` and "
        "`scripts/build_skull_atlas.py`). The derivative is released under the same license, CC BY 3.0.\n").encode()])
    atomic_write_bytes(out / "LICENSE", [(
        "The reference skull in this folder is licensed under the Creative Commons Attribution 3.0 Unported "
        "License (CC BY 3.0).\nLegal code: https://creativecommons.org/licenses/by/3.0/legalcode\n\n"
        f"Attribution: {CREDIT}.\n").encode()])
    print(f"wrote {out}: {len(mesh.vertices)} vertices, {int(part.sum())} on the mandible; "
          f"registration {reg.info['cranium']}, {reg.info['nonrigid']['median_residual_mm']} mm median residual")
    if args.docs:
        render_docs(mesh, part, landmarks, args.docs)
    return 0


def render_docs(mesh: Mesh, part: np.ndarray, landmarks: LandmarkSet, folder: Path) -> None:
    from facerecon.render import render_landmarks

    folder.mkdir(parents=True, exist_ok=True)
    render_landmarks(mesh, landmarks, folder / "landmarks.png", title="reference skull", scalars=part.astype(float))


if __name__ == "__main__":
    sys.exit(main())
