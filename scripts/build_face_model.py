#!/usr/bin/env python
"""Build the face prior's identity modes and the expression shapes in ``resources/template/`` from the ICT Face
Model Light.

Reads ``../shared/data/ict-face-model/ict_face_model_light.npz`` (MIT, (c) 2020 USC Institute for Creative
Technologies): the 100 PCA identity modes (``identityNNN.obj - neutral``, weights ~ N(0, 1)) on the model's 26,719
vertices. Keeps the template's vertices (``ict_index`` of the built template), turns ICT's axes and centimetres
into LPS millimetres exactly as the template build does, and writes

- ``ict_identity.npz``  ``modes`` (100, V, 3) float16: the displacement (mm) of weight 1 per mode and vertex
  (float16 rounds by at most 0.004 mm; the largest displacement is 13 mm),
- ``face_model.json``   version, frame, units, source SHA-256, the neutral's agreement with the template, the mean
  displacement per mode,
- ``ict_expressions.npz`` ``shapes`` (E, V, 3) float16: the 55 expression blendshapes that move the skin (mm at
  weight 1), and ``expressions.json``: their names, upstream's FACS table (``facs.csv``), provenance.

The output is a pure function of the inputs: running the script twice gives byte-identical files.

Usage::

    python scripts/build_face_model.py [--source FILE] [--template DIR]
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np

from facerecon.volume.files import atomic_write_bytes

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SOURCE = REPO / ".." / "shared" / "data" / "ict-face-model" / "ict_face_model_light.npz"
DEFAULT_TEMPLATE = REPO / "resources" / "template"
VERSION = "ict-identity-1.0"
EXPRESSIONS_VERSION = "ict-expressions-1.0"
MIN_EXPRESSION_MM = 0.1  # a shape moving no template vertex further is not kept
sys.path.insert(0, str(REPO / "scripts"))
from build_template import ICT_TO_LPS  # noqa: E402 - the template's own axes and units


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", type=Path, default=DEFAULT_SOURCE, help="ict_face_model_light.npz")
    ap.add_argument("--template", type=Path, default=DEFAULT_TEMPLATE, help="the built template folder (output too)")
    args = ap.parse_args(argv)
    with np.load(args.source, allow_pickle=False) as src:
        neutral, identity = src["neutral"].astype(np.float64), src["identity"].astype(np.float64)
        names = [str(n) for n in src["identity_names"]]
    with np.load(args.template / "ict_head_skin.npz", allow_pickle=False) as tpl:
        index, vertices = tpl["ict_index"], tpl["vertices_lps"]
    mismatch = float(np.abs(neutral[index] @ ICT_TO_LPS.T - vertices).max())
    if mismatch > 1e-3:
        print(f"{args.source}: its neutral mesh is not the template's ({mismatch:.3g} mm apart)", file=sys.stderr)
        return 1
    modes = identity[:, index] @ ICT_TO_LPS.T  # vectors: the rotation and the scale, no origin
    stored = modes.astype(np.float16)
    buf = io.BytesIO()
    np.savez_compressed(buf, modes=stored)
    info = {
        "name": "ICT Face Model Light identity modes on the facerecon template",
        "version": VERSION,
        "frame": "LPS",
        "units": "mm",
        "modes": len(modes),
        "mode_names": names,
        "prior": "weights ~ N(0, 1) per mode (upstream randomize_identity)",
        "source": {"file": "ict-face-model/ict_face_model_light.npz",
                   "sha256": _sha256(args.source),
                   "license": "MIT, (c) 2020 USC Institute for Creative Technologies (LICENSE)",
                   "url": "https://github.com/ICT-VGL/ICT-FaceKit"},  # fmt: skip
        "template_version": json.loads((args.template / "template.json").read_text())["version"],
        "conversion": "template vertices (ict_index) kept; L = 10 x, P = -10 z, S = 10 y; stored as float16",
        "neutral_vs_template_max_mm": round(mismatch, 6),
        "float16_max_error_mm": round(float(np.abs(stored.astype(np.float64) - modes).max()), 5),
        "mean_displacement_mm": [round(float(x), 3) for x in np.linalg.norm(modes, axis=2).mean(1)],
        "build": {"script": "scripts/build_face_model.py", "command": "python scripts/build_face_model.py"},
    }
    atomic_write_bytes(args.template / "ict_identity.npz", [buf.getvalue()])
    atomic_write_bytes(args.template / "face_model.json", [(json.dumps(info, indent=1) + "\n").encode()])
    print(f"face model {VERSION}: {len(modes)} modes on {modes.shape[1]} vertices -> {args.template}")
    write_expressions(args.source, args.template, index, info["template_version"])
    return 0


def write_expressions(source: Path, template: Path, index: np.ndarray, template_version: str) -> None:
    """``ict_expressions.npz`` (``shapes`` (E, V, 3) float16, mm at weight 1) and ``expressions.json`` (names, the
    FACS table of ``facs.csv`` beside the source, provenance). Shapes that do not move the template's skin (the
    pupils' dilation: the eyeballs are not in the template) are left out."""
    with np.load(source, allow_pickle=False) as src:
        shapes = src["expression"].astype(np.float64)[:, index] @ ICT_TO_LPS.T
        names = [str(n) for n in src["expression_names"]]
    keep = np.linalg.norm(shapes, axis=2).max(1) > MIN_EXPRESSION_MM
    shapes, kept = shapes[keep], [n for n, k in zip(names, keep, strict=True) if k]
    stored = shapes.astype(np.float16)
    buf = io.BytesIO()
    np.savez_compressed(buf, shapes=stored)
    facs_csv = source.with_name("facs.csv")
    with facs_csv.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    facs, count = {}, {}
    for row in rows:
        count[row["au"]] = count.get(row["au"], 0) + 1
    for row in rows:  # an action unit listed once per side (AU30, jaw sideways) becomes AU30L and AU30R
        side = "L" if "left" in row["name"].lower() else "R" if "right" in row["name"].lower() else ""
        facs[row["au"] + side if count[row["au"]] > 1 else row["au"]] = {"name": row["name"],
                                                                         "shapes": row["shapes"].split()}
    info = {
        "name": "ICT Face Model Light expression shapes on the facerecon template",
        "version": EXPRESSIONS_VERSION, "frame": "LPS", "units": "mm", "names": kept,
        "left_out": {n: f"moves the template's skin by under {MIN_EXPRESSION_MM} mm" for n, k in
                     zip(names, keep, strict=True) if not k},
        "facs": facs,
        "source": {"file": "ict-face-model/ict_face_model_light.npz", "sha256": _sha256(source),
                   "facs_file": "ict-face-model/facs.csv", "facs_sha256": _sha256(facs_csv),
                   "license": "MIT, (c) 2020 USC Institute for Creative Technologies (LICENSE)",
                   "url": "https://github.com/ICT-VGL/ICT-FaceKit"},
        "template_version": template_version,
        "conversion": "template vertices (ict_index) kept; L = 10 x, P = -10 z, S = 10 y; stored as float16",
        "float16_max_error_mm": round(float(np.abs(stored.astype(np.float64) - shapes).max()), 5),
        "max_displacement_mm": {n: round(float(x), 2) for n, x in zip(kept, np.linalg.norm(shapes, axis=2).max(1),
                                                                          strict=True)},
        "build": {"script": "scripts/build_face_model.py", "command": "python scripts/build_face_model.py"},
    }  # fmt: skip
    atomic_write_bytes(template / "ict_expressions.npz", [buf.getvalue()])
    atomic_write_bytes(template / "expressions.json", [(json.dumps(info, indent=1) + "\n").encode()])
    print(f"expressions {EXPRESSIONS_VERSION}: {len(kept)} shapes, {len(facs)} action units -> {template}")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


if __name__ == "__main__":
    raise SystemExit(main())
