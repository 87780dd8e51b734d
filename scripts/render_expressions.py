#!/usr/bin/env python
"""Render every expression preset on a reconstruction in its colours, frontal and oblique, into one PNG
(``docs/expressions/``).

Usage::

    facerecon reconstruct resources/samples/vhf/vhf_head_1mm.mha --out /tmp/recon \\
        --landmarks resources/samples/vhf/skull_landmarks.mrk.json --guides resources/samples/vhf/guides.json
    python scripts/render_expressions.py /tmp/recon docs/expressions/presets_sample.png

The presets are posed by `facerecon pose` itself (the folder's own fit, the jaw about the skull's hinge, the skin
kept out of the bone; ``reconstruction_NAME.ply`` written into the folder); the texture and the eyes' colours are
the folder's (``reconstruction_texture.png``, ``eyes.ply``), the eyes' sockets follow each preset's lids and the
mouth's inside its lips, as the glb's morph targets do.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from PIL import Image

from facerecon.fitting.colour import texture_uv
from facerecon.fitting.expressions import PRESETS, shipped_expressions
from facerecon.fitting.eyes import place_eyes, with_sockets
from facerecon.fitting.landmarks import read_markups
from facerecon.fitting.mouth import cavity
from facerecon.fitting.template import load_template
from facerecon.jobs import pose
from facerecon.render import add_meshes, centre_radius, head_meshes, panels, set_view, write_png
from facerecon.session.records import template_openings
from facerecon.volume.mesh import read_ply, read_ply_colours


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a reconstruction folder")
    ap.add_argument("out", type=Path, help="the PNG to write")
    args = ap.parse_args(argv)
    head = read_ply(args.folder / "reconstruction.ply")
    ex = shipped_expressions(len(head.vertices))
    made = pose(args.folder, {n: ex.shape_weights(n) for n in PRESETS})
    record = json.loads((args.folder / "reconstruction.json").read_text())
    template = load_template()
    image = np.asarray(Image.open(args.folder / "reconstruction_texture.png").convert("RGB"))
    eyes_ply = args.folder / "eyes.ply"
    frame = {k: np.asarray(v, float) for k, v in record["extra_landmarks"]["head_frame"].items()}
    bare, _ = place_eyes(read_markups(args.folder / "skull_landmarks.mrk.json"), frame["left"], frame["anterior"],
                         frame["superior"])  # fmt: skip
    if eyes_ply.is_file():  # the folder's iris colour: eyes.ply starts with a globe, laid out as every globe
        globe = read_ply_colours(eyes_ply)[: len(bare[0].colours)] if bare else None
        bare = [dataclasses.replace(eye, colours=globe) for eye in bare]
    else:
        bare = []
    edges, lips = template_openings(template)
    mouth_ply = args.folder / "mouth.ply"  # the folder's lip colour: the cavity's colours, laid out as every cavity's
    mouth_rgb = read_ply_colours(mouth_ply) if mouth_ply.is_file() else None
    centre, radius = centre_radius(head)
    with panels((2, len(PRESETS)), (220 * len(PRESETS), 470)) as pl:
        for k, name in enumerate(PRESETS):
            posed = read_ply(args.folder / made[name]["file"])
            parts = [(e.mesh, e.colours) for e in with_sockets(bare, posed.vertices, edges, frame["left"])]
            if mouth_rgb is not None:
                parts.append((cavity(posed.vertices[lips], frame["anterior"], (0.0, 0.0, 0.0))[0], mouth_rgb))
            meshes = head_meshes(posed, (texture_uv(template), template.face_uv, image), parts)
            for row, view in enumerate(("front", "oblique")):
                pl.subplot(row, k)
                pl.set_background("#f4f1ec")
                add_meshes(pl, meshes)
                if row == 0:
                    pl.add_text(name, position=(6, 208), font_size=10, color="black")  # a fixed size in every panel
                set_view(pl, centre + [0.0, 0.0, 12.0], radius * 0.66, view)
        image = pl.screenshot(return_img=True)
    write_png(image, args.out, {"Software": "scripts/render_expressions.py",
                                "Source": f"{args.folder} (input sha256 {record['input']['sha256']}); "
                                          f"expressions {ex.version}"})  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
