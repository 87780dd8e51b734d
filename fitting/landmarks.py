"""Named landmarks: the catalogue, landmark sets in LPS mm, and 3D Slicer markups JSON files.

A :class:`LandmarkSet` is names + ``(N, 3)`` LPS points + a status per point (``defined``, ``undefined`` for
anatomy that is absent from the scan, ``preview`` for automatic guesses awaiting confirmation). It reads and writes
Slicer's markups schema v1.0.3 (``.mrk.json``), so Slicer opens the files the program writes and vice versa.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.resources import resource_path
from facerecon.volume.errors import FaceReconError
from facerecon.volume.files import atomic_write_bytes

from ._io import read_json_object

MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)
STATUSES = ("defined", "undefined", "preview")


class LandmarkError(FaceReconError, ValueError):
    """A landmark file or set that cannot be used (unknown labels, bad coordinates, wrong schema)."""


@dataclass(frozen=True)
class CatalogueEntry:
    id: str
    base: str
    side: str
    region: str
    kind: str
    name: str
    definition: str


@lru_cache(maxsize=1)
def load_catalogue() -> dict[str, CatalogueEntry]:
    """The landmark catalogue (``resources/landmarks/catalogue.csv``), keyed by id, in file order."""
    path = resource_path("landmarks", "catalogue.csv")
    with path.open(newline="", encoding="utf-8") as fh:
        rows = [line for line in fh if not line.startswith("#")]
    entries = {}
    for row in csv.DictReader(rows):
        entries[row["id"]] = CatalogueEntry(**row)
    return entries


def skull_landmark_ids() -> list[str]:
    """The 38 skull landmarks (each with a skin partner and a tissue depth), in catalogue order."""
    return [k for k, e in load_catalogue().items() if e.kind == "skull_skin"]


def skin_only_ids() -> list[str]:
    return [k for k, e in load_catalogue().items() if e.kind == "skin"]


@dataclass
class LandmarkSet:
    """Named points in LPS mm with a status each.

    Parameters
    ----------
    names : list of str
        Labels (catalogue ids such as ``g`` or ``ch_L``, or free names for extra landmarks).
    points_lps : (N, 3) ndarray
        Positions in LPS mm; rows whose status is ``undefined`` are NaN.
    status : list of str
        ``defined``, ``undefined`` or ``preview`` per point.
    descriptions : list of str, optional
        Free text per point (e.g. an automatic detector's reason).
    """

    names: list[str]
    points_lps: np.ndarray
    status: list[str] = field(default_factory=list)
    descriptions: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.names = list(self.names)
        self.points_lps = np.asarray(self.points_lps, dtype=float).reshape(-1, 3)
        n = len(self.names)
        if self.points_lps.shape[0] != n:
            raise LandmarkError(f"`points_lps` must have shape ({n}, 3), got {self.points_lps.shape}")
        if len(set(self.names)) != n:
            dup = sorted({x for x in self.names if self.names.count(x) > 1})
            raise LandmarkError(f"duplicate landmark names: {', '.join(dup)}")
        if not self.status:
            self.status = ["defined" if np.all(np.isfinite(p)) else "undefined" for p in self.points_lps]
        if len(self.status) != n or any(s not in STATUSES for s in self.status):
            raise LandmarkError(f"`status` must hold one of {STATUSES} per point")
        if not self.descriptions:
            self.descriptions = [""] * n
        bad = [nm for nm, s, p in zip(self.names, self.status, self.points_lps, strict=True)
               if s != "undefined" and not np.all(np.isfinite(p))]  # fmt: skip
        if bad:
            raise LandmarkError(f"landmarks {', '.join(bad)} are marked defined but have no finite position")

    def __len__(self) -> int:
        return len(self.names)

    def __contains__(self, name: str) -> bool:
        return name in self.names and self.status[self.names.index(name)] != "undefined"

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            i = self.names.index(name)
        except ValueError:
            raise KeyError(f"no landmark {name!r}; have {', '.join(self.names)}") from None
        return self.points_lps[i]

    def defined(self) -> LandmarkSet:
        """The subset with a position (status defined or preview)."""
        keep = [i for i, s in enumerate(self.status) if s != "undefined"]
        return self.subset([self.names[i] for i in keep])

    def subset(self, names: list[str]) -> LandmarkSet:
        idx = [self.names.index(n) for n in names]
        return LandmarkSet([self.names[i] for i in idx], self.points_lps[idx], [self.status[i] for i in idx],
                           [self.descriptions[i] for i in idx], dict(self.info))  # fmt: skip

    def with_point(self, name: str, point_lps: np.ndarray, *, status: str = "defined") -> LandmarkSet:
        """A copy with `name` moved to (or added at) `point_lps`."""
        out = self.subset(self.names)
        if name in out.names:
            i = out.names.index(name)
            out.points_lps[i] = point_lps
            out.status[i] = status
        else:
            out.names.append(name)
            out.points_lps = np.vstack([out.points_lps, point_lps])
            out.status.append(status)
            out.descriptions.append("")
        return out

    def as_dict(self) -> dict[str, list[float] | None]:
        return {n: (None if s == "undefined" else [round(float(c), 4) for c in p])
                for n, p, s in zip(self.names, self.points_lps, self.status, strict=True)}  # fmt: skip


def write_markups(landmarks: LandmarkSet, path: str | Path, *, name: str = "landmarks",
                  provenance: dict[str, Any] | None = None) -> None:  # fmt: skip
    """Write :func:`markups_bytes` to `path` atomically."""
    atomic_write_bytes(path, [markups_bytes(landmarks, name=name, provenance=provenance)])


def markups_bytes(landmarks: LandmarkSet, *, name: str = "landmarks",
                  provenance: dict[str, Any] | None = None) -> bytes:  # fmt: skip
    """A Slicer markups JSON (schema v1.0.3) fiducial list in LPS mm.

    Labels are the landmark names; undefined points get ``positionStatus: undefined`` and position [0, 0, 0]
    (Slicer's own convention). `provenance` is stored under a top-level ``facerecon`` key (the schema allows extra
    properties; Slicer ignores it).
    """
    catalogue = load_catalogue()
    points = []
    for i, (label, p, status, desc) in enumerate(
        zip(landmarks.names, landmarks.points_lps, landmarks.status, landmarks.descriptions, strict=True)
    ):
        entry = catalogue.get(label)
        description = desc or (entry.name if entry else "")
        points.append({
            "id": str(i + 1),
            "label": label,
            "description": description,
            "associatedNodeID": "",
            "position": [0.0, 0.0, 0.0] if status == "undefined" else [round(float(c), 5) for c in p],
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True,
            "locked": False,
            "visibility": True,
            "positionStatus": status,
        })  # fmt: skip
    doc: dict[str, Any] = {
        "@schema": MARKUPS_SCHEMA,
        "markups": [{
            "type": "Fiducial",
            "name": name,
            "coordinateSystem": "LPS",
            "coordinateUnits": "mm",
            "locked": False,
            "fixedNumberOfControlPoints": False,
            "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": len(points),
            "controlPoints": points,
            "measurements": [],
            "display": {"visibility": True, "opacity": 1.0, "color": [0.4, 1.0, 1.0],
                        "selectedColor": [1.0, 0.5, 0.5], "glyphScale": 1.5, "textScale": 2.0,
                        "pointLabelsVisibility": True},
        }],  # fmt: skip
    }
    if provenance:
        doc["facerecon"] = provenance
    return (json.dumps(doc, indent=2) + "\n").encode("utf-8")


def read_markups(path: str | Path) -> LandmarkSet:
    """Read the first fiducial list of a Slicer markups JSON file (LPS or RAS; returned in LPS mm).

    Raises
    ------
    LandmarkError
        One line naming the file and the problem.
    """
    path = Path(path)
    doc = read_json_object(path, LandmarkError, "markups JSON file")
    markups = doc.get("markups")
    if not isinstance(markups, list) or not markups:
        raise LandmarkError(f"{path}: no 'markups' list (is this a 3D Slicer .mrk.json file?)")
    fid = next((m for m in markups if isinstance(m, dict) and m.get("type") in ("Fiducial", None)), None)
    if fid is None:
        raise LandmarkError(f"{path}: holds no Fiducial markup (types: {[m.get('type') for m in markups]})")
    system = fid.get("coordinateSystem", "LPS")
    if system not in ("LPS", "RAS"):
        raise LandmarkError(f"{path}: coordinateSystem {system!r} is neither LPS nor RAS")
    units = fid.get("coordinateUnits", "mm")
    if units not in ("mm", ["mm", "UCUM", "millimeter"]):
        raise LandmarkError(f"{path}: coordinateUnits {units!r}; only mm is supported")
    names, pts, status, desc = [], [], [], []
    for k, cp in enumerate(fid.get("controlPoints", [])):
        label = cp.get("label") or f"point-{k + 1}"
        st = cp.get("positionStatus", "defined")
        if st not in STATUSES:
            raise LandmarkError(f"{path}: point {label!r} has positionStatus {st!r}")
        pos = cp.get("position")
        if st != "undefined":
            if not (isinstance(pos, list) and len(pos) == 3 and all(isinstance(c, (int, float)) for c in pos)):
                raise LandmarkError(f"{path}: point {label!r} has no valid 3-number position: {pos!r}")
            p = np.array(pos, float)
            if system == "RAS":
                p[:2] *= -1.0
        else:
            p = np.full(3, np.nan)
        names.append(label)
        pts.append(p)
        status.append(st)
        desc.append(cp.get("description", ""))
    return _landmarks_of_file(path, names, pts, status, desc)


def _landmarks_of_file(path: Path, names: list[str], points: list[np.ndarray], status: list[str],
                       descriptions: list[str]) -> LandmarkSet:  # fmt: skip
    """The LandmarkSet read from `path` (LPS); a set that cannot be (duplicate names, ...) names the file."""
    try:
        return LandmarkSet(names, np.array(points).reshape(-1, 3), status, descriptions, {"source": str(path)})
    except LandmarkError as exc:
        raise LandmarkError(f"{path}: {exc}") from None


FCSV_COLUMNS = "id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"


def fcsv_bytes(landmarks: LandmarkSet) -> bytes:
    """3D Slicer's older markups format (``.fcsv``, version 4.11, LPS): one row per point with a position;
    undefined points have no row (the format has no status)."""
    import io

    buf = io.StringIO()
    buf.write(f"# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n# columns = {FCSV_COLUMNS}\n")
    w = csv.writer(buf, lineterminator="\n")
    for k, (name, p, s, d) in enumerate(zip(landmarks.names, landmarks.points_lps, landmarks.status,
                                            landmarks.descriptions, strict=True)):  # fmt: skip
        if s != "undefined":
            w.writerow([f"vtkMRMLMarkupsFiducialNode_{k}", *(f"{c:.5f}" for c in p), 0, 0, 0, 1, 1, 1, 0, name, d, ""])
    return buf.getvalue().encode("utf-8")


def write_fcsv(landmarks: LandmarkSet, path: str | Path) -> None:
    """Write :func:`fcsv_bytes` to `path` atomically."""
    atomic_write_bytes(path, [fcsv_bytes(landmarks)])


def read_fcsv(path: str | Path) -> LandmarkSet:
    """Read a 3D Slicer ``.fcsv`` markups file (LPS or RAS; returned in LPS mm).

    Raises
    ------
    LandmarkError
        One line naming the file and the problem.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise LandmarkError(f"{path}: cannot read as a .fcsv file: {getattr(exc, 'strerror', None) or exc}") from None
    system, columns, rows = "LPS", FCSV_COLUMNS.split(","), []
    for line in text.splitlines():
        if line.startswith("#"):
            key, _, value = line[1:].partition("=")
            key, value = key.strip().lower(), value.strip()
            if key == "coordinatesystem":
                system = {"0": "RAS", "1": "LPS"}.get(value, value.upper())
            elif key == "columns":
                columns = [c.strip() for c in value.split(",")]
        elif line.strip():
            rows.append(line)
    if system not in ("LPS", "RAS"):
        raise LandmarkError(f"{path}: CoordinateSystem {system!r} is neither LPS nor RAS")
    if not {"x", "y", "z"} <= set(columns):
        raise LandmarkError(f"{path}: the columns line names no x, y, z ({', '.join(columns)})")
    names, pts, desc = [], [], []
    for n, row in enumerate(csv.reader(rows), 1):
        rec = dict(zip(columns, row, strict=False))
        try:
            p = np.array([float(rec["x"]), float(rec["y"]), float(rec["z"])])
        except (KeyError, ValueError):
            raise LandmarkError(f"{path}: point {n} has no valid x, y, z: {row!r}") from None
        if system == "RAS":
            p[:2] *= -1.0
        names.append(rec.get("label") or f"point-{n}")
        pts.append(p)
        desc.append(rec.get("desc", ""))
    return _landmarks_of_file(path, names, pts, ["defined"] * len(names), desc)
