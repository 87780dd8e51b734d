#!/usr/bin/env python
"""Build the face prior's identity modes in ``resources/template/`` from the ICT Face Model Light.

Reads ``../shared/data/ict-face-model/ict_face_model_light.npz`` (MIT, (c) 2020 USC Institute for Creative
Technologies): the 100 PCA identity modes (``identityNNN.obj - neutral``, weights ~ N(0, 1)) on the model's 26,719
vertices. Keeps the template's vertices (``ict_index`` of the built template), turns ICT's axes and centimetres
into LPS millimetres exactly as the template build does, and writes

- ``ict_identity.npz``  ``modes`` (100, V, 3) float16: the displacement (mm) of weight 1 per mode and vertex
  (float16 rounds by at most 0.004 mm; the largest displacement is 13 mm),
- ``face_model.json``   version, frame, units, source SHA-256, the neutral's agreement with the template, the mean
  displacement per mode.

The output is a pure function of the inputs: running the script twice gives byte-identical files.

Usage::

    python scripts/build_face_model.py [--source FILE] [--template DIR]
"""

from __future__ import annotations

import argparse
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
                   "sha256": hashlib.sha256(args.source.read_bytes()).hexdigest(),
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
