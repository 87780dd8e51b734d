"""Place the 38 skull landmarks by definition on the planning CT ``rt-head-chus082``: a held-out reference.

Run from the repository root with ``../shared/data`` present (about a minute)::

    python scripts/place_chus082_landmarks.py            # landmarks, renders and the docs table
    python scripts/place_chus082_landmarks.py --no-render

Writes ``resources/references/rt-head-chus082/skull_landmarks.mrk.json`` (3D Slicer markups, LPS mm, description =
the rule used and its doubt) with its credit, ``docs/references/rt-head-chus082/README.md`` and the renders there.
These reference landmarks are what ``facerecon bench`` measures the automatic landmarks against on a head the
reference skull was not built from.

Method: the rules of ``scripts/place_vhf_landmarks.py`` (Kähler, Haber & Seidel 2003, Table 1), on the skull that
``facerecon extract`` gives for this scan (cranium and mandible: spine, mask, holder and couch left out), with this
CT's seeds and its dentition:

- both jaws are edentulous (no tooth crown anywhere in the scan, resorbed alveolar ridges): ``id`` is the mandible's
  midline alveolar crest, the lower second-molar stations lie along the fitted arch at mean crown widths, and the
  lower occlusal plane runs through crest heights raised by mean crown heights; there are no teeth guides;
- thin bone lost below the bone level between the 3 mm slices (the upper alveolar ridge) leaves the landmarks
  defined on it undefined, each with the reason (a rule that placed a point anyway is
  caught by the plausibility checks below); the nasal bones and the anterior maxilla are there since the
  extraction keeps the face's front under the mask (they were cut off with it before, and n, na, a, sd, tr were
  undefined);
- the mouth is held open by a bite block (the mandible turned ~20 deg about the condyles): the arches are seen from
  the middle of the gap between the jaws, and the mandible has its own frame (as on the sample);
- 3 mm slices: heights (z) are read from a trilinear interpolation of 3 mm samples, so thin edges (nasal bones, the
  alveolar crests, the orbital floors) are rounder and up to ~1.5 mm off in height.

The seeds below only start rules that search their own windows; the automatic landmarks were not used.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from place_vhf_landmarks import (
    CEJ_TO_CREST,
    CROWN_HEIGHT_LOWER_I1,
    ROOT,
    Placer,
    Scene,
    closest_on_mesh,
    finish,
    frame_dict,
    place_all,
    render_docs,
    table_rows,
    write_reference_markups,
)
from scipy.spatial import cKDTree

from facerecon.session import Case, steps
from facerecon.session.provenance import hash_input
from facerecon.volume.files import atomic_write_bytes

DATA = ROOT.parent / "shared" / "data" / "rt-head-chus082"
OUT = ROOT / "resources" / "references" / "rt-head-chus082"
DOCS = ROOT / "docs" / "references" / "rt-head-chus082"
SCRIPT = "scripts/place_chus082_landmarks.py"
CREDIT = ("M. Vallières et al., \"Data from Head-Neck-PET-CT\", The Cancer Imaging Archive (2017), "
          "doi:10.7937/K9/TCIA.2017.8oje5q00; Vallières M. et al., Sci Rep 7:10117 (2017), "
          "doi:10.1038/s41598-017-10371-5; Clark K. et al., J Digit Imaging 26(6):1045-1057 (2013)")
#: Bone voxels farther than this from the extracted skull are blanked for the rays (spine, hyoid, bite block).
BLANK_MM = 4.0
#: Shorter nasal bones (nasion to rhinion) than this are a rule that lost their thin tips, not anatomy (adults ~20-25).
MIN_NASAL_BONES_MM = 12.0


def build_scene(case: Case) -> tuple[Scene, dict]:
    volume = steps.load(case)
    surfaces = steps.extract(case)
    level = float(surfaces.thresholds.bone)
    field = volume.hu.astype(np.float32)
    kji = np.argwhere(field >= level)
    d, _ = cKDTree(surfaces.skull.vertices).query(volume.index_to_lps(kji[:, ::-1]), distance_upper_bound=BLANK_MM)
    far = ~np.isfinite(d)
    field[tuple(kji[far].T)] = 0.0
    return Scene(volume, surfaces.skull, level, field), surfaces.thresholds.as_dict()


class Chus082Placer(Placer):
    # Seeds read off the CT (LPS mm): the openings of the bony ear canals on coronal slices, the orbit centres on a
    # frontal range image; the cranium's symmetry fit uses the skull above the hard palate.
    eam_seeds = {"L": (63.0, 33.0, 33.0), "R": (-58.0, 39.0, 30.0)}
    orbit_seeds = {"L": (29.0, -38.0, 60.0), "R": (-30.0, -36.0, 57.0)}
    cranium_min_z = 20.0
    orbit_bridge_px = 4
    #: The open mouth: the gap between the alveolar ridges lies lower than on the sample (set from the midline).
    gap_z = -50.0
    arch_ray_mm = {"lower": 45.0, "upper": 45.0}
    upper_ridge_in_ct = False  # a height map from the gap between the jaws finds only the palate's thickest parts

    def review(self) -> None:
        """Plausibility checks of rules that place their point whatever the CT shows; a point that fails is
        undefined, with the reason. Nothing placed after them depends on the points they take back."""
        F, pts = self.frame, self.points
        length = float(np.linalg.norm(pts["na"] - pts["n"]))
        self.extra["nasal_bones_n_to_na_mm"] = round(length, 1)
        if length < MIN_NASAL_BONES_MM:
            self.undefine("na", f"the nasal bones' rule ends {length:.1f} mm from nasion (adults ~20-25 mm): their "
                                "thin lower part lies below the bone level in this 3 mm CT")
            self.undefine("n", "the nasal-root concavity has no lower side (the nasal bones are lost below the bone "
                               "level), so its deepest point is not determined")
        sci = 0.5 * (F.local(pts["sci_L"])[2] + F.local(pts["sci_R"])[2])
        for side in ("L", "R"):
            z = F.local(pts[f"fe_{side}"])[2]
            if z > sci + 55.0 - 1.5:
                self.undefine(f"fe_{side}", "no boss inside the search window: the largest residual from the "
                                            f"forehead sphere lies on the window's upper edge ({z - sci:.0f} mm above "
                                            "the supraorbital level); 3 mm slice terraces on the forehead are as high "
                                            "as the bosses")
        for side in ("L", "R"):
            # The medial rim lies in front of the lateral rim (the orbits face forwards and outwards): a medial crest
            # behind the lateral one is the thin medial wall, not its margin.
            behind = float(F.local(pts[f"en_{side}"])[1] - F.local(pts[f"ex_{side}"])[1])
            self.extra[f"en_{side}_behind_ex_mm"] = round(behind, 1)
            if behind > 0.0:
                self.undefine(f"en_{side}", f"the medial crest found lies {behind:.0f} mm behind the lateral orbital "
                                            "rim: the thin medial rim is lost between the 3 mm slices and the rule "
                                            "met the medial wall")

    def place_mandible_midline(self) -> None:
        """id: the edentulous mandible's alveolar crest in its midline; pog, b, me by the sample's rules."""
        M = self.mframe
        zs, prof = self.front_profile(M, -130.0, -30.0)
        ok = np.isfinite(prof[:, 1]) & (prof[:, 1] < -45.0)
        run = min(self.runs(ok), key=lambda r: zs[r[0]])  # the symphysis
        cz, cp = zs[run[0]:run[1]], prof[run[0]:run[1]]
        # The crest: the highest bone on the midline, rays downwards over the front 15 mm of the symphysis.
        front = float(np.nanmin(cp[:, 1]))
        ys = np.arange(front - 2.0, front + 15.0 + 1e-9, 0.25)
        starts = np.stack([np.zeros_like(ys), ys, np.full_like(ys, cz[-1] + 15.0)], 1)
        hit, t = self.scene.cast(M.world(starts), -M.R[2], length=40)
        loc = M.local(hit)
        i = int(np.nanargmax(loc[:, 2]))
        crest = hit[i]
        self.put("id", crest,
                 "infradentale: the mandible is edentulous (no lower incisors), so the midline alveolar crest stands "
                 "in: the highest point of the symphysis in the mandible's midsagittal plane (rays along -z' over "
                 "its front 15 mm)",
                 "no lower incisors: the CEJ level is unknown and the resorbed ridge lies lower than it did; 3 mm "
                 "slices round the crest (+-1.5 mm in height)")
        self.crest_lower = crest
        id_z = loc[i, 2]
        win = (cz > cz[0] + 2.0) & (cz < id_z - 8.0)
        pog_i = np.nonzero(win)[0][np.argmin(cp[win, 1])]
        self.extra["mandible_offset_at_pog_mm"] = round(float(self.frame.local(M.world(cp[pog_i]))[0]), 2)
        self.put("pog", M.world(cp[pog_i]),
                 "pogonion: the most anterior (min y') point of the chin on the mandible's own midsagittal profile "
                 "(from 2 mm above its lowest ray to 8 mm below id)")
        # b: deepest point of the profile behind the chord pog-id.
        seg = cp[pog_i:np.searchsorted(cz, id_z) + 1]
        chord = seg[-1, 1:] - seg[0, 1:]
        chord = chord / np.linalg.norm(chord)
        rel = seg[:, 1:] - seg[0, 1:]
        depth = rel[:, 0] * chord[1] - rel[:, 1] * chord[0]
        b_i = int(np.nanargmax(depth))
        self.put("b", M.world(seg[b_i]),
                 "supramentale: the deepest point, measured from the chord pog-id, of the mandible's midsagittal "
                 "profile",
                 f"a shallow concavity ({depth[b_i]:.1f} mm) on a resorbed, edentulous symphysis")
        self.place_menton(cp[pog_i])

    def lower_incisal_point(self) -> np.ndarray:
        """No lower incisors: the alveolar crest raised by a mean lower central crown height and the crest gap."""
        M = self.mframe
        return M.world(M.local(self.crest_lower) + np.array([0.0, 0.0, CROWN_HEIGHT_LOWER_I1 + CEJ_TO_CREST]))

    def place_teeth_guides(self) -> None:
        self.guide_notes["teeth"] = "edentulous: no teeth guides"
        self.supporting = {}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-render", action="store_true", help="skip the PNG renders")
    args = ap.parse_args(argv)
    if not (DATA / "dicom").is_dir():
        print(f"{DATA / 'dicom'}: not found (the planning CT of ../shared/data)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    case = Case.open(DATA / "dicom")
    scene, thresholds = build_scene(case)
    print(f"skull: {scene.skull.n_triangles:,} triangles at bone level {scene.level:.2f} HU")
    P = place_all(scene, placer=Chus082Placer)
    P.review()
    res = finish(P)
    snap = res["snap_mm"]
    worst = max(snap, key=snap.get)
    print(f"snap to the skull mesh: max {snap[worst]:.3f} mm ({worst}), mean {np.mean(list(snap.values())):.3f} mm")
    provenance = {
        "script": SCRIPT,
        "ct": "../shared/data/rt-head-chus082/dicom",
        "ct_sha256": hash_input(DATA / "dicom")["sha256"],
        "bone_level_hu": round(scene.level, 3),
        "thresholds": thresholds,
        "skull_mesh": {"facerecon extract": "defaults", "triangles": scene.skull.n_triangles},
        "midsagittal_plane": {"normal_lps": np.round(P.plane["normal"], 6).tolist(), "d_mm": round(P.plane["d"], 4),
                              "mean_residual_mm": round(P.plane["residual_mm"], 3)},  # fmt: skip
        "frankfort_frame": frame_dict(P.frame),
        "porion_lps": {k: np.round(v, 3).tolist() for k, v in P.porions.items()},
        "snap_max_mm": round(float(snap[worst]), 4),
        "measurements": json.loads(json.dumps(P.extra, default=float)),
        "credit": CREDIT,
    }  # fmt: skip
    porions, _ = closest_on_mesh(scene.skull, np.array([P.porions["L"], P.porions["R"]]))
    why = "porion (helper, not a catalogue landmark): top of the bony external auditory meatus"
    write_reference_markups(P, res, OUT / "skull_landmarks.mrk.json", name="rt-head-chus082 reference skull landmarks",
                            provenance=provenance, helpers={"po_L": (porions[0], why), "po_R": (porions[1], why)})
    atomic_write_bytes(OUT / "CREDIT.md", [(
        "# rt-head-chus082 reference landmarks\n\n"
        "`skull_landmarks.mrk.json` holds skull landmarks placed by `scripts/place_chus082_landmarks.py` on the CT "
        "of subject HN-CHUS-082 of the TCIA collection Head-Neck-PET-CT, licensed under Creative Commons "
        f"Attribution 3.0 (https://creativecommons.org/licenses/by/3.0/). Credit: {CREDIT}.\n\n"
        "Only landmark coordinates derived from the CT are here (no image data); they are released under the same "
        "license.\n").encode()])
    print(f"wrote {OUT.relative_to(ROOT)}/skull_landmarks.mrk.json")
    if not args.no_render:
        for path in render_docs(P, res["final"], None, docs=DOCS, prefix="chus082", label="rt-head-chus082"):
            print(f"wrote {path.relative_to(ROOT)}")
    write_docs(P, res, thresholds)
    print(f"wrote {(DOCS / 'README.md').relative_to(ROOT)} in {time.perf_counter() - t0:.0f} s")
    return 0


def write_docs(P: Placer, res: dict, thresholds: dict) -> None:
    F = P.frame
    n, d = P.plane["normal"], P.plane["d"]
    lines = [
        "# Held-out reference: skull landmarks of the planning CT rt-head-chus082",
        "",
        "Generated by `python scripts/place_chus082_landmarks.py` (do not edit by hand): the 38 skull landmarks of",
        "Kähler, Haber & Seidel 2003 (Table 1) placed by the explicit geometric rules of the bundled sample",
        "(`docs/samples/README.md`) on the skull `facerecon extract` gives for this scan, written to",
        "`resources/references/rt-head-chus082/skull_landmarks.mrk.json` (3D Slicer markups, LPS mm). The reference",
        "skull of the automatic landmarks is built from the sample alone, so these are a held-out test of it",
        "(`facerecon bench`, section `landmarks_held_out`).",
        "",
        "The CT: TCIA Head-Neck-PET-CT, subject HN-CHUS-082 (CC BY 3.0; credit in",
        "`resources/references/rt-head-chus082/CREDIT.md`): 512 x 512 x 134, 1.17 mm pixels, 3 mm slices, a",
        "thermoplastic mask, a bite block holding the mouth open, the head in a holder on the couch.",
        "",
        f"- Bone level {P.scene.level:.1f} HU; skull mesh {P.scene.skull.n_triangles:,} triangles.",
        f"- Midsagittal plane: n = ({n[0]:.5f}, {n[1]:.5f}, {n[2]:.5f}), n·p = {d:.3f} mm (LPS); mean mirror "
        f"residual {P.plane['residual_mm']:.2f} mm.",
        f"- Frankfort frame: z' = ({F.R[2][0]:.5f}, {F.R[2][1]:.5f}, {F.R[2][2]:.5f}).",
        f"- The mandible's own symmetry plane: n = {np.round(P.mandible_plane['normal'], 4).tolist()}; its midline "
        f"is {abs(P.extra['mandible_offset_at_pog_mm']):.1f} mm "
        f"{'right' if P.extra['mandible_offset_at_pog_mm'] < 0 else 'left'} of the cranial midline at the chin.",
        f"- Mandibular plane at {P.extra['mandibular_plane_angle_to_FH_deg']} deg to FH (mouth held open by the bite "
        "block).",
        "- Dentition: **both jaws are edentulous**: id is the mandible's midline alveolar crest; sbm2 and ol are",
        "  estimates along the lower arch (mean crown widths and heights), flagged below.",
        f"- Undefined ({len(P.undefined)}): {', '.join(P.undefined)}: thin bone that the 3 mm slices lose below the "
        "bone level",
        "  (the upper alveolar ridge), or a rule without",
        "  an extreme in its window; the reasons are in the table. They are left out of the held-out comparison.",
        "- What the comparison means: the references follow written rules, not an examiner's eye; the detector "
        "constructs",
        "  most of its points by the same definitions (`fitting/autolandmarks.py`), so the held-out figure measures "
        "how well",
        "  registration and rules find those constructions on an unseen head, not agreement with an examiner.",
        "- 3 mm slices: heights of thin edges are uncertain by about half a slice.",
        f"- Every point is snapped to the skull mesh; largest snap {max(res['snap_mm'].values()):.2f} mm.",
        "",
        "| id | L (mm) | P (mm) | S (mm) | rule | doubt |",
        "|---|---:|---:|---:|---|---|",
        *table_rows(P, res),
        "",
        "## Renders",
        "",
    ]
    lines += [f"![{p.stem}]({p.name})" for p in sorted(DOCS.glob("chus082_landmarks_*.png"))]
    lines.append("")
    atomic_write_bytes(DOCS / "README.md", ["\n".join(lines).encode("utf-8")])


if __name__ == "__main__":
    sys.exit(main())
