"""The case: one CT and everything the examiner chose and the program derived from it, in one object.

A :class:`Case` holds the input, the `Volume`, the surfaces, the skull's acceleration structures, the skull
landmarks (status, confidence and reason per landmark as fields), the hint guides, the table and fit choices, the
reconstruction and the evaluation. Edits go through its methods, which bump a revision counter per kind of input;
every derived product remembers the revisions it was made from, so :meth:`Case.stale` says what an edit outdated.

The case is Qt-free and prints nothing; the steps that fill it are in :mod:`facerecon.session.steps`, its folder
format in :mod:`facerecon.session.folder`. Its shape follows 3D Slicer's parameter node: the state a workstation
shows and a command line run records is one object, saved as one folder.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.fitting.autolandmarks import LOW_CONFIDENCE, Detection, FieldOfView, Registration, carried_directions
from facerecon.fitting.evaluate import Evaluation
from facerecon.fitting.hints import GUIDE_POINTS, GuideError, Guides, HintOptions
from facerecon.fitting.landmarks import LandmarkError, LandmarkSet, load_catalogue, skull_landmark_ids
from facerecon.fitting.reconstruct import (
    Reconstruction,
    ReconstructOptions,
    SkullContext,
    check_exclusions,
    check_options,
)
from facerecon.fitting.skull_atlas import load_atlas
from facerecon.fitting.tables import DepthTable, load_table
from facerecon.fitting.template import Template, load_template
from facerecon.volume.files import readable
from facerecon.volume.mesh import Mesh
from facerecon.volume.model import Volume
from facerecon.volume.surfaces import DEFAULT_MIN_PIECE_FRACTION, DEFAULT_TARGET_TRIANGLES, Surfaces

from .provenance import hash_input, sha256_file

#: A skull landmark's status in the case: not yet placed, placed (or moved) by the examiner, placed by the
#: automatic detector and not touched since, or known to be absent from the scan.
STATUSES = ("pending", "placed", "automatic", "undefined")

#: What each derived product depends on, among the kinds of input an edit can change (:meth:`Case.state_key`).
DEPENDS = {
    "surfaces": ("input",),
    "detection": ("input",),
    "reconstruction": ("input", "landmarks", "guides", "table", "fit"),
    "evaluation": ("input", "landmarks", "guides", "table", "fit", "truth"),
}


@dataclass
class Landmark:
    """One skull landmark of the catalogue in a case (LPS mm)."""

    name: str
    point_lps: np.ndarray | None = None
    status: str = "pending"
    confidence: float | None = None  # automatic landmarks only, 0-1
    reason: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise LandmarkError(f"landmark {self.name!r}: status must be one of {STATUSES}, got {self.status!r}")
        if self.point_lps is not None:
            self.point_lps = np.asarray(self.point_lps, float).reshape(3)
            if not np.all(np.isfinite(self.point_lps)):
                raise LandmarkError(f"landmark {self.name!r}: position must be 3 finite numbers")
        if self.status in ("placed", "automatic") and self.point_lps is None:
            raise LandmarkError(f"landmark {self.name!r} is {self.status} but has no position")

    @property
    def defined(self) -> bool:
        return self.status in ("placed", "automatic")

    @property
    def low_confidence(self) -> bool:
        return self.status == "automatic" and self.confidence is not None and self.confidence < LOW_CONFIDENCE


@dataclass(frozen=True)
class ExtractChoice:
    """How the surfaces are extracted (None = chosen from the histogram)."""

    series_uid: str | None = None
    skin_hu: float | None = None
    bone_hu: float | None = None
    target_triangles: int = DEFAULT_TARGET_TRIANGLES
    smooth_iterations: int = 0
    min_piece_fraction: float = DEFAULT_MIN_PIECE_FRACTION


@dataclass(frozen=True)
class TableChoice:
    """Which tissue depths the fit uses: a shipped table and its column, or the user's own CSV; exclusions."""

    table: str = "rhine1984"
    sex: str = "F"
    build: str = "normal"
    csv: Path | None = None
    exclude: tuple[str, ...] = ()
    allow_fallback: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "exclude", tuple(self.exclude))
        if self.csv is not None:
            object.__setattr__(self, "csv", Path(self.csv))
        check_exclusions(self.exclude)


@dataclass(frozen=True)
class FitChoice:
    """The fit's options beyond the table (paper §4.2-4.3)."""

    hints: HintOptions | None = HintOptions()
    extra_landmarks: bool = True
    normal_radius_mm: float = 5.0
    direction_overrides: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    #: Validation only: the depths measured on the case's own skin along the fit's directions (perfect depths).
    depths_from_ct: bool = False
    #: The statistical face prior fitted before the warp: "ict" (the template's identity modes) or "none".
    face_model: str = "none"

    def __post_init__(self) -> None:
        pairs = dict(self.direction_overrides).items()
        object.__setattr__(self, "direction_overrides", tuple((str(k), tuple(float(c) for c in v)) for k, v in pairs))
        # Refused when chosen, before any CT is read.
        check_options(ReconstructOptions(normal_radius_mm=self.normal_radius_mm, face_model=self.face_model,
                                         direction_overrides=dict(self.direction_overrides)))


@dataclass
class TrueSkinComparison:
    """The evaluation of a reconstruction against the true skin, with the landmark depth rows beside it."""

    evaluation: Evaluation
    landmark_depths: list[dict[str, Any]]
    truth: Path | None  # another CT than the case's own, or None
    thresholds: dict[str, Any]
    truth_skin: Mesh


class Case:
    """One reconstruction case. Create it with :meth:`open` (a CT), fill it with the steps, save it with
    :func:`facerecon.session.folder.save_case`.

    Attributes hold the latest product of each step (or None); :meth:`stale` says which of them an edit has
    outdated. Products stay in place when outdated, so a view can keep showing them until the step reruns.
    """

    def __init__(self, input_path: str | Path | None = None, *, extract: ExtractChoice = ExtractChoice(),
                 table: TableChoice = TableChoice(), fit: FitChoice = FitChoice()) -> None:  # fmt: skip
        self.input: Path | None = None if input_path is None else Path(input_path)
        self.extract_choice = extract
        self.table_choice = table
        self.fit_choice = fit
        self.volume: Volume | None = None
        self.surfaces: Surfaces | None = None
        self.skull_registration: tuple[Mesh, Registration] | None = None  # (skull it was made on, registration)
        #: A registration read back from a folder (``registration.npz``), taken by the extraction when the bone
        #: surface it makes is the one the registration was made on (:func:`~facerecon.fitting.autolandmarks.made_on`).
        self.recorded_registration: Registration | None = None
        self.field_of_view: FieldOfView | None = None
        self.axes_known: bool = True
        self.landmarks: dict[str, Landmark] = {n: Landmark(n) for n in skull_landmark_ids()}
        self.landmarks_source: dict[str, Any] = {"kind": "none"}
        self.detection: Detection | None = None
        self.guides: Guides | None = None
        self.guides_source: dict[str, Any] = {"kind": "none"}
        self.reconstruction: Reconstruction | None = None
        self.versus_true_skin: dict[str, Any] | None = None
        self.comparison: TrueSkinComparison | None = None
        self.truth: Path | None = None
        self.timings: dict[str, dict[str, float]] = {}
        self.notes: list[str] = []
        self.input_record: dict[str, Any] | None = None  # hash_input of the CT (cached)
        self._revision = {"landmarks": 0, "guides": 0}
        self._made: dict[str, dict[str, int]] = {}
        self._skull_context: SkullContext | None = None
        self._reference_directions: tuple[Registration, float, dict] | None = None
        #: The reference directions a saved fit used, for a case read back without its registration.
        self.recorded_reference_directions: dict[str, tuple[float, float, float]] = {}
        self.volume_key: tuple | None = None  # (input, series) the volume was read from

    @classmethod
    def open(cls, input_path: str | Path, **choices: Any) -> Case:
        """A new case on the CT at `input_path` (nothing is read until a step needs it)."""
        return cls(input_path, **choices)

    # --- what is current -------------------------------------------------------------------------------------
    def _bump(self, *kinds: str) -> None:
        for kind in kinds:
            self._revision[kind] += 1

    def state_key(self, kind: str) -> str:
        """What a product made now depends on, for one kind of input: the choice itself for the choices (so
        choosing a build and choosing back leaves the fit current), an edit counter for landmarks and guides."""
        if kind == "input":
            return repr((None if self.input is None else str(self.input.resolve()), self.extract_choice))
        if kind == "table":
            return repr(self.table_choice)
        if kind == "fit":
            return repr(self.fit_choice)
        if kind == "truth":
            return repr(None if self.truth is None else str(self.truth.resolve()))
        return str(self._revision[kind])

    def mark_made(self, product: str) -> None:
        """Record that `product` was just computed from the current inputs (called by the steps)."""
        self._made[product] = {k: self.state_key(k) for k in DEPENDS[product]}

    def is_current(self, product: str, kinds: tuple[str, ...] | None = None) -> bool:
        """Whether `product` was made from the current inputs (of `kinds` only, if given)."""
        made = self._made.get(product)
        return made is not None and all(self.state_key(k) == v for k, v in made.items()
                                        if kinds is None or k in kinds)  # fmt: skip

    def stale(self) -> list[str]:
        """The products that exist but were made from inputs edited since."""
        have = {"surfaces": self.surfaces, "detection": self.detection, "reconstruction": self.reconstruction,
                "evaluation": self.comparison}  # fmt: skip
        return [p for p, v in have.items() if v is not None and not self.is_current(p)]

    # --- edits -----------------------------------------------------------------------------------------------
    def set_extract_choice(self, choice: ExtractChoice) -> None:
        if choice != self.extract_choice:
            self.extract_choice = choice

    def set_table_choice(self, choice: TableChoice) -> None:
        if choice != self.table_choice:
            self.table_choice = choice

    def set_fit_choice(self, choice: FitChoice) -> None:
        if choice != self.fit_choice:
            self.fit_choice = choice

    def set_truth(self, truth: str | Path | None) -> None:
        truth = None if truth is None else Path(truth)
        if truth != self.truth:
            self.truth = truth

    def place_landmark(self, name: str, point_lps: np.ndarray, *, reason: str = "placed by the examiner") -> None:
        """Place or move skull landmark `name` (status ``placed``; any automatic confidence is dropped)."""
        self._known(name)
        self.landmarks[name] = Landmark(name, np.asarray(point_lps, float), "placed", None, reason)
        self._bump("landmarks")

    def set_landmark(self, landmark: Landmark) -> None:
        """Replace one skull landmark as it is (any status: an undo puts an automatic one back as it was)."""
        self._known(landmark.name)
        self.landmarks[landmark.name] = landmark
        self._bump("landmarks")

    def clear_landmark(self, name: str, *, undefined: bool = False) -> None:
        """Remove skull landmark `name`'s position: ``pending`` (to be placed) or ``undefined`` (not in the scan)."""
        self._known(name)
        self.landmarks[name] = Landmark(name, None, "undefined" if undefined else "pending", None,
                                        "marked absent by the examiner" if undefined else "")  # fmt: skip
        self._bump("landmarks")

    def set_landmarks(self, landmarks: dict[str, Landmark], source: dict[str, Any]) -> None:
        """Replace every skull landmark (catalogue ids missing from `landmarks` become pending)."""
        unknown = [n for n in landmarks if n not in self.landmarks]
        if unknown:
            raise LandmarkError(f"not skull landmarks of the catalogue: {', '.join(unknown)}")
        self.landmarks = {n: landmarks.get(n, Landmark(n)) for n in skull_landmark_ids()}
        self.landmarks_source = dict(source)
        self._bump("landmarks")

    def set_landmark_set(self, landmark_set: LandmarkSet, source: dict[str, Any], *,
                         status: str = "placed") -> list[str]:  # fmt: skip
        """Take the skull landmarks of a file (a :class:`LandmarkSet`); returns the names it has that are not skull
        landmarks of the catalogue (ignored, e.g. skin-only or extra points)."""
        catalogue = self.landmarks
        ignored = [n for n in landmark_set.names if n not in catalogue]
        chosen = {}
        for n, p, s, d in zip(landmark_set.names, landmark_set.points_lps, landmark_set.status,
                              landmark_set.descriptions, strict=True):  # fmt: skip
            if n in catalogue:
                chosen[n] = Landmark(n, None, "undefined", None, d) if s == "undefined" else Landmark(n, p, status,
                                                                                                      None, d)
        self.set_landmarks(chosen, source)
        return ignored

    def set_guides(self, guides: Guides | None, source: dict[str, Any]) -> None:
        self.guides = guides
        self.guides_source = dict(source)
        self._bump("guides")

    def move_guide(self, name: str, point_lps: np.ndarray) -> None:
        """Move (or add) one hint guide point (paper Fig. 7), e.g. after the examiner drags it."""
        if name not in GUIDE_POINTS:
            raise GuideError(f"unknown guide point {name!r}; known: {', '.join(GUIDE_POINTS)}")
        points = dict(self.guides.points) if self.guides is not None else {}
        points[name] = np.asarray(point_lps, float).reshape(3)
        info = dict(self.guides.info) if self.guides is not None else {}
        self.guides = Guides(points, "edited by the examiner", info)
        self.guides_source = {**self.guides_source, "edited": True}
        self._bump("guides")

    def remove_guide(self, name: str) -> None:
        if self.guides is not None and name in self.guides.points:
            points = {k: v for k, v in self.guides.points.items() if k != name}
            self.guides = Guides(points, self.guides.source, dict(self.guides.info))
            self._bump("guides")

    def _known(self, name: str) -> None:
        if name not in self.landmarks:
            raise LandmarkError(f"{name!r} is not a skull landmark of the catalogue; "
                                f"known: {', '.join(self.landmarks)}")  # fmt: skip

    # --- views of the state for the core ---------------------------------------------------------------------
    def landmark_set(self) -> LandmarkSet:
        """The skull landmarks as the core takes them: every catalogue id, undefined where not placed."""
        names = list(self.landmarks)
        pts = np.array([lm.point_lps if lm.defined else np.full(3, np.nan) for lm in self.landmarks.values()])
        status = ["defined" if lm.defined else "undefined" for lm in self.landmarks.values()]
        desc = [lm.reason for lm in self.landmarks.values()]
        automatic = all(lm.status != "placed" for lm in self.landmarks.values()) and any(
            lm.status == "automatic" for lm in self.landmarks.values())
        return LandmarkSet(names, pts, status, desc, {"automatic": automatic})

    def defined_landmarks(self) -> list[str]:
        return [n for n, lm in self.landmarks.items() if lm.defined]

    def pending_landmarks(self) -> list[str]:
        return [n for n, lm in self.landmarks.items() if lm.status == "pending"]

    def low_confidence_landmarks(self) -> list[str]:
        return [n for n, lm in self.landmarks.items() if lm.low_confidence]

    def reconstruct_options(self) -> ReconstructOptions:
        t, f = self.table_choice, self.fit_choice
        return ReconstructOptions(sex=t.sex, build=t.build, exclude=t.exclude, allow_fallback=t.allow_fallback,
                                  normal_radius_mm=f.normal_radius_mm, extra_landmarks=f.extra_landmarks,
                                  hints=f.hints, direction_overrides=dict(f.direction_overrides),
                                  face_model=f.face_model,
                                  reference_directions=self.reference_directions())  # fmt: skip

    def reference_directions(self) -> dict[str, tuple[float, float, float]]:
        """The reference skull's depth directions carried onto this skull by its registration, made once per
        registration and normal radius; without one, those a saved fit recorded (a case read back from a folder
        fits as it did), else none."""
        reg, radius = self.registration, self.fit_choice.normal_radius_mm
        if reg is None:
            return dict(self.recorded_reference_directions)
        held = self._reference_directions
        if held is None or held[0] is not reg or held[1] != radius:
            held = self._reference_directions = (reg, radius, carried_directions(load_atlas(), reg, radius))
        return held[2]

    @property
    def registration(self) -> Registration | None:
        """The reference skull's registration to the case's skull as it is now (None when none was made, or it was
        made on a skull the case no longer has)."""
        made_for, reg = self.skull_registration or (None, None)
        return reg if self.surfaces is not None and made_for is self.surfaces.skull else None

    @property
    def table(self) -> DepthTable:
        return _table(self.table_choice.table, self.table_choice.csv)

    @property
    def template(self) -> Template:
        return _template()

    def skull_context(self) -> SkullContext:
        """The acceleration structures on the current skull (built once per extraction)."""
        if self.surfaces is None:
            raise LandmarkError("the skull is not extracted yet (run the extract step)")
        ctx = self._skull_context
        # Built again when the skull is another mesh, or the CT (which the skin-skull check asks) was read since.
        if ctx is None or ctx.skull is not self.surfaces.skull or ctx.volume is not self.volume:
            ctx = self._skull_context = SkullContext(
                self.surfaces.skull, volume=self.volume,
                bone_level=self.surfaces.thresholds.bone if self.volume is not None else None)
        return ctx

    def input_hash(self) -> dict[str, Any]:
        """`hash_input` of the CT (computed once; the folder reader restores it)."""
        if self.input_record is None:
            if self.input is None:
                raise LandmarkError("the case has no input CT")
            extra = self.volume.meta.get("data_files", ()) if self.volume is not None else ()
            self.input_record = hash_input(self.input, extra)
        return self.input_record

    @property
    def title(self) -> str:
        """The input's file name, as text that can be shown and stored (see :func:`readable`)."""
        return readable(self.input.name) if self.input is not None else "(no input)"


@functools.lru_cache(maxsize=8)
def _table_cached(name: str, csv: str | None, csv_sha: str | None) -> DepthTable:
    return load_table(name, csv_path=csv)


def _table(name: str, csv: Path | None) -> DepthTable:
    # A user's CSV is read again when its content changed (keyed by its hash).
    sha = sha256_file(csv) if csv is not None and csv.is_file() else None
    table = _table_cached(name, None if csv is None else str(csv), sha)
    return dataclasses.replace(table)


@functools.lru_cache(maxsize=1)
def _template() -> Template:
    return load_template()


def catalogue_groups() -> dict[str, list[str]]:
    """The catalogue's skull landmarks grouped as a palette shows them: midline, bilateral (and skin-only)."""
    cat = load_catalogue()
    groups: dict[str, list[str]] = {"midline": [], "bilateral": [], "skin-only": []}
    for key, entry in cat.items():
        if entry.kind == "skin":
            groups["skin-only"].append(key)
        elif key.endswith(("_L", "_R")):
            groups["bilateral"].append(key)
        else:
            groups["midline"].append(key)
    return groups


__all__ = ["Case", "Landmark", "ExtractChoice", "TableChoice", "FitChoice", "TrueSkinComparison", "STATUSES",
           "DEPENDS", "catalogue_groups"]
