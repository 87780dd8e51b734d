"""Reconstruction hints from forensic practice (Kähler et al. 2003 §4.3) as explicit guides in mm.

Guides are LPS points measured on the skull (``guides.json``): nasal aperture edges, nasal spine base and tip,
canine/premolar junctions or canine lateral surfaces, enamel/root transitions and incisor edges. The rules move the
skin targets of ``al``, ``prn``, ``ch`` (skin-only) and ``sd``, ``id`` (lip margins) in the head frame's frontal view
(left-right = horizontal guides' position, superior = vertical); a second warp then refines the face.

Rules, selectable per feature. The paper's are the defaults but for the nose tip: Rynn et al.'s regressions
measured better than Krogman's rule on both development heads with every table (true skin -> reconstruction within
2.5 mm, automatic landmarks: the sample 41.7 -> 46.1 % with the obese build, 20.3 -> 21.2 % normal, 26.8 -> 27.4 % with
the T-Table; rt-head-chus082 50.6 -> 51.6 % normal, 43.8 -> 45.0 % T-Table). On rt-head-chus082's resorbed maxilla
the nasal spine measures 3.4 mm and Krogman's rule put the tip 15 mm in front of nasion; its nose stands 34.5 mm,
Rynn's 32 mm.

========== ================ ==============================================================================
feature    rule             what it does
========== ================ ==============================================================================
nose_width paper            al at the aperture's widest points + 5 mm lateral on each side (Caucasoid)
nose_tip   krogman          prn on the extension of the nasal spine, 3 × spine length beyond the
                            mid-philtrum depth marker (Krogman, in Taylor 2001 p. 443)
nose_tip   rynn2010         prn (0.9·X − 2) mm below nasion and (0.83·Y − 3.5) mm in front of the
                            rhinion–subspinale line at that height; X = nasion–acanthion, Y = rhinion–subspinale
                            (Rynn et al. 2010; facerecon's reading of the regressions, see domain notes)
mouth      paper            ch horizontally at the canine / first premolar junctions
mouth      stephan2003      mouth width = 1.32 × intercanine width (Stephan & Henneberg 2003), centred
lips       paper            sd and id skin targets vertically at the upper / lower enamel-root transitions;
                            ch vertically `parting_offset_mm` above the upper incisor edge
========== ================ ==============================================================================

References
----------
Stephan CN, Henneberg M. Predicting mouth width from inter-canine width. J Forensic Sci 48(4), 2003.
Rynn C, Wilkinson CM, Peters HL. Prediction of nasal morphology from the skull. Forensic Sci Med Pathol 6, 2010.
doi:10.1007/s12024-009-9124-6
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.volume.errors import FaceReconError

from ._io import read_json_object
from .frame import HeadFrame

RULES = {"nose_width": ("paper", "off"), "nose_tip": ("krogman", "rynn2010", "off"),
         "mouth": ("paper", "stephan2003", "off"), "lips": ("paper", "off")}  # fmt: skip
GUIDE_POINTS = ("nasal_aperture_L", "nasal_aperture_R", "nasal_spine_base", "nasal_spine_tip", "canine_premolar_L",
                "canine_premolar_R", "canine_lateral_L", "canine_lateral_R", "upper_cej", "lower_cej",
                "upper_incisor_edge", "lower_incisor_edge")  # fmt: skip


class GuideError(FaceReconError, ValueError):
    """A guides file or rule choice that cannot be used."""


@dataclass
class Guides:
    points: dict[str, np.ndarray]
    source: str = ""
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class HintOptions:
    nose_width: str = "paper"
    nose_tip: str = "rynn2010"
    mouth: str = "paper"
    lips: str = "paper"
    nose_wing_margin_mm: float = 5.0
    parting_offset_mm: float = 1.0

    def __post_init__(self) -> None:
        for feature, allowed in RULES.items():
            if getattr(self, feature) not in allowed:
                raise GuideError(f"hint rule {feature}={getattr(self, feature)!r}; choose one of {', '.join(allowed)}")


def load_guides(path: str | Path) -> Guides:
    """Read a ``guides.json`` (``{"frame": "LPS", "units": "mm", "points": {name: [x, y, z]}}``)."""
    path = Path(path)
    doc = read_json_object(path, GuideError, "guides JSON file")
    if doc.get("frame", "LPS") != "LPS" or doc.get("units", "mm") != "mm":
        raise GuideError(f"{path}: guides must be in LPS mm, got frame {doc.get('frame')!r} units {doc.get('units')!r}")
    pts = {}
    for name, value in (doc.get("points") or {}).items():
        if name not in GUIDE_POINTS:
            raise GuideError(f"{path}: unknown guide point {name!r}; known: {', '.join(GUIDE_POINTS)}")
        arr = np.asarray(value, dtype=float)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise GuideError(f"{path}: guide point {name!r} must be 3 finite numbers, got {value!r}")
        pts[name] = arr
    return Guides(pts, str(path), {k: v for k, v in doc.items() if k != "points"})


def apply_hints(
    targets: dict[str, np.ndarray],
    skull: dict[str, np.ndarray],
    guides: Guides,
    frame: HeadFrame,
    options: HintOptions = HintOptions(),
) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """New skin targets for the hinted landmarks and a report of every rule applied or skipped.

    `targets` holds the current skin targets (LPS) of every landmark, skin-only ones at their first-warp positions;
    `skull` the skull landmarks (LPS). Only the coordinates a rule speaks of are changed (frontal-view guides move a
    point left-right or up-down, never in depth, except the nose tip which the rules place in depth).
    """
    g = {k: frame.coords(v[None])[0] for k, v in guides.points.items()}
    t = {k: frame.coords(v[None])[0] for k, v in targets.items()}
    s = {k: frame.coords(v[None])[0] for k, v in skull.items()}
    out: dict[str, np.ndarray] = {}
    report: list[dict[str, Any]] = []

    def need(rule: str, names: list[str], pool: dict[str, np.ndarray]) -> bool:
        missing = [n for n in names if n not in pool]
        if missing:
            report.append({"rule": rule, "applied": False, "reason": f"missing {', '.join(missing)}"})
        return not missing

    def move(name: str, coords: np.ndarray, rule: str, detail: str) -> None:
        new = t[name].copy() if name not in out else frame.coords(out[name][None])[0]
        for axis, value in enumerate(coords):
            if value is not None:
                new[axis] = value
        out[name] = frame.point(new)[0]
        moved = round(float(np.linalg.norm(out[name] - targets[name])), 2)
        report.append({"rule": rule, "applied": True, "landmark": name, "moved_mm": moved, "detail": detail})

    if options.nose_width == "paper" and need("nose_width", ["nasal_aperture_L", "nasal_aperture_R"], g) and need(
        "nose_width", ["al_L", "al_R"], t
    ):
        m = options.nose_wing_margin_mm
        move("al_L", np.array([g["nasal_aperture_L"][0] + m, None, None], object), "nose_width:paper",
             f"aperture edge + {m} mm")  # fmt: skip
        move("al_R", np.array([g["nasal_aperture_R"][0] - m, None, None], object), "nose_width:paper",
             f"aperture edge + {m} mm")  # fmt: skip

    if options.nose_tip == "krogman" and need("nose_tip", ["nasal_spine_base", "nasal_spine_tip"], g) and need(
        "nose_tip", ["a", "prn"], t
    ):
        v = g["nasal_spine_tip"] - g["nasal_spine_base"]
        length = float(np.linalg.norm(v))
        if v[1] <= 1e-6:
            reason = "nasal spine does not point forward"
            report.append({"rule": "nose_tip:krogman", "applied": False, "reason": reason})
        else:
            anterior = t["a"][1] + 3.0 * length
            superior = g["nasal_spine_tip"][2] + (anterior - g["nasal_spine_tip"][1]) * v[2] / v[1]
            move("prn", np.array([0.0, anterior, superior], object), "nose_tip:krogman",
                 f"spine {length:.1f} mm; tip 3 x spine beyond the mid-philtrum marker")  # fmt: skip
    elif options.nose_tip == "rynn2010" and need("nose_tip", ["n", "na", "a"], s) and need(
        "nose_tip", ["nasal_spine_tip"], g
    ) and need("nose_tip", ["prn"], t):
        x = float(np.linalg.norm(s["n"] - g["nasal_spine_tip"]))
        y = float(np.linalg.norm(s["na"] - s["a"]))
        line = (s["a"] - s["na"]) / y
        superior = s["n"][2] - (0.9 * x - 2.0)
        # the rhinion-subspinale line at the pronasale's height, then (0.83 Y - 3.5) mm straight forward
        k = (superior - s["na"][2]) / line[2] if abs(line[2]) > 1e-6 else 0.0
        anterior = (s["na"] + k * line)[1] + (0.83 * y - 3.5)
        tip = np.array([0.0, anterior, superior])
        move("prn", np.array([0.0, tip[1], tip[2]], object), "nose_tip:rynn2010",
             f"X={x:.1f} mm, Y={y:.1f} mm")  # fmt: skip

    if options.mouth == "paper" and need("mouth", ["canine_premolar_L", "canine_premolar_R"], g) and need(
        "mouth", ["ch_L", "ch_R"], t
    ):
        move("ch_L", np.array([g["canine_premolar_L"][0], None, None], object), "mouth:paper", "canine/premolar")
        move("ch_R", np.array([g["canine_premolar_R"][0], None, None], object), "mouth:paper", "canine/premolar")
    elif options.mouth == "stephan2003" and need("mouth", ["canine_lateral_L", "canine_lateral_R"], g) and need(
        "mouth", ["ch_L", "ch_R"], t
    ):
        width = 1.32 * (g["canine_lateral_L"][0] - g["canine_lateral_R"][0])
        mid = 0.5 * (g["canine_lateral_L"][0] + g["canine_lateral_R"][0])
        detail = f"mouth width 1.32 x intercanine = {width:.1f} mm"
        move("ch_L", np.array([mid + width / 2, None, None], object), "mouth:stephan2003", detail)
        move("ch_R", np.array([mid - width / 2, None, None], object), "mouth:stephan2003", detail)

    if options.lips == "paper":
        if need("lips", ["upper_cej"], g) and need("lips", ["sd"], t):
            move("sd", np.array([None, None, g["upper_cej"][2]], object), "lips:paper", "upper enamel/root")
        if need("lips", ["lower_cej"], g) and need("lips", ["id"], t):
            move("id", np.array([None, None, g["lower_cej"][2]], object), "lips:paper", "lower enamel/root")
        if need("lips", ["upper_incisor_edge"], g) and need("lips", ["ch_L", "ch_R"], t):
            z = g["upper_incisor_edge"][2] + options.parting_offset_mm
            for name in ("ch_L", "ch_R"):
                move(name, np.array([None, None, z], object), "lips:paper",
                     f"parting line {options.parting_offset_mm} mm above the incisor edge")  # fmt: skip
    return out, report
