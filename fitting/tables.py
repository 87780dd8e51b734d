"""Soft-tissue depth tables: the shipped Rhine & Moore 1984 table and the 2023 T-Table, user CSVs, and explicit
fallbacks.

A table file is a CSV with a ``#`` header block (source, population, method, units, version, uncertain cells) and
one row per landmark base id with columns ``M_slender .. F_obese``; or one pooled column ``depth_mm`` (the 2023
T-Table: sex and build do not apply), optionally with ``sd_mm``; or, for a user's own measurements, two columns
``id,depth_mm`` (one value per landmark id, e.g. ``zy_L``, or per base id such as ``zy``). A shipped table's header
may name its own fallback file (``# fallbacks: FILE``); otherwise ``fallbacks.csv`` applies.
"""

from __future__ import annotations

import csv
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.resources import resource_path
from facerecon.volume.errors import FaceReconError

SEXES = ("F", "M")
BUILDS = ("slender", "normal", "obese")
SHIPPED = {"rhine1984": "rhine_moore_1984.csv", "ttable2023": "ttable2023.csv"}


class TableError(FaceReconError, ValueError):
    """A tissue-depth table that cannot be used, or a landmark it has no value for."""


@dataclass
class DepthTable:
    """Tissue depths in mm by landmark, sex and build (or a single column for a user's own table)."""

    name: str
    header: dict[str, str]
    values: dict[str, dict[str, float | None]]  # base or id -> column ("M_normal" or "depth_mm") -> mm
    alternatives: dict[str, str] = field(default_factory=dict)
    sha256: str = ""
    path: str = ""
    fallbacks: dict[str, tuple[str, str]] = field(default_factory=dict)  # base -> (source base, reason)
    sds: dict[str, float] = field(default_factory=dict)  # base or id -> SD (mm), where the table gives one

    @property
    def single_column(self) -> bool:
        """One depth per landmark: sex and build do not apply (a pooled table, or a user's own measurements)."""
        return all(set(v) <= {"depth_mm"} for v in self.values.values())

    def sd(self, landmark_id: str, *, allow_fallback: bool = True) -> tuple[float, str] | None:
        """The table's SD (mm) for `landmark_id` and where it came from (a fallback's source lends its SD too), or
        None where the table gives none."""
        base = _base(landmark_id)
        for key in (landmark_id, base):
            if key in self.sds:
                return self.sds[key], f"{self.name} {key} sd_mm"
        if allow_fallback and base in self.fallbacks and self.fallbacks[base][0] in self.sds:
            source, reason = self.fallbacks[base]
            return self.sds[source], f"fallback: {self.name} {source} sd_mm ({reason})"
        return None

    def depth(self, landmark_id: str, *, sex: str, build: str, allow_fallback: bool = True) -> tuple[float, str]:
        """Depth (mm) for `landmark_id` (e.g. ``zy_L``) and where it came from.

        Raises
        ------
        TableError
            When the table has no value and no fallback applies (or fallbacks are disallowed).
        """
        base = _base(landmark_id)
        column = "depth_mm" if self.single_column else _column(sex, build)
        for key in (landmark_id, base):
            value = self.values.get(key, {}).get(column)
            if value is not None:
                return value, f"{self.name} {key} {column}"
        if allow_fallback and base in self.fallbacks:
            source, reason = self.fallbacks[base]
            value = self.values.get(source, {}).get(column)
            if value is not None:
                return value, f"fallback: {self.name} {source} {column} ({reason})"
        raise TableError(
            f"tissue-depth table {self.name!r} has no {column} value for landmark {landmark_id!r}"
            + ("" if allow_fallback else " (fallbacks disabled)")
            + "; exclude it (`exclude`) or use a table that has it"
        )

    def describe(self) -> dict[str, Any]:
        out = {"name": self.name, "path": self.path, "sha256": self.sha256, "header": self.header,
               "uncertain_cells": self.alternatives}  # fmt: skip
        if self.single_column:
            out["sex_and_build"] = "do not apply: one depth per landmark (the sex and build chosen are not used)"
        return out


#: What a depth measured on the case's own CT says about itself, wherever it is recorded.
VALIDATION_ONLY = ("VALIDATION ONLY: tissue depths measured on this CT's own skin (perfect depths) - the face was "
                   "in the scan; never for casework")


@dataclass
class MeasuredDepths(DepthTable):
    """Depths measured on the case's own skin along each landmark's depth direction (`measured`: id -> mm, None
    where the ray met no skin), the `base` table standing in where nothing was measured. For validation: what
    the method reaches when the table is perfect."""

    measured: dict[str, float | None] = field(default_factory=dict)
    base: DepthTable | None = None
    #: The same measurement for any other depth rays the fit casts (the extra landmarks on the arcs, §4.2):
    #: ``along(points (N, 3), directions (N, 3)) -> (N,) mm``, NaN where a ray meets no skin.
    along: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None

    @property
    def single_column(self) -> bool:
        return True

    def depth(self, landmark_id: str, *, sex: str, build: str, allow_fallback: bool = True) -> tuple[float, str]:
        value = self.measured.get(landmark_id)
        if value is not None:
            return value, "measured on this CT's skin along the fit's depth direction (validation only)"
        if self.base is None:
            raise TableError(f"no skin met along {landmark_id!r}'s depth direction and no table to stand in")
        v, source = self.base.depth(landmark_id, sex=sex, build=build, allow_fallback=allow_fallback)
        return v, f"no skin met along the depth direction: {source}"

    def sd(self, landmark_id: str, *, allow_fallback: bool = True) -> tuple[float, str] | None:
        return None if self.measured.get(landmark_id) is not None or self.base is None else \
            self.base.sd(landmark_id, allow_fallback=allow_fallback)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "validation_only": VALIDATION_ONLY,
                "measured_mm": {k: None if v is None else round(v, 2) for k, v in self.measured.items()},
                "stand_in": None if self.base is None else self.base.describe(),
                "sex_and_build": "do not apply: the depths are this head's own"}  # fmt: skip


def _base(landmark_id: str) -> str:
    return landmark_id.rsplit("_", 1)[0] if landmark_id.endswith(("_L", "_R")) else landmark_id


def _column(sex: str, build: str) -> str:
    if sex not in SEXES:
        raise TableError(f"sex must be one of {', '.join(SEXES)}, got {sex!r}")
    if build not in BUILDS:
        raise TableError(f"build must be one of {', '.join(BUILDS)}, got {build!r}")
    return f"{sex}_{build}"


def _parse(path: Path, name: str) -> DepthTable:
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8-sig")
    except FileNotFoundError:
        raise TableError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TableError(f"{path}: cannot read tissue-depth table ({exc})") from None
    header: dict[str, str] = {}
    body = []
    last_key = None
    for line in text.splitlines():
        if line.startswith("#"):
            content = line[1:].strip()
            if ":" in content and not content.startswith(" "):
                key, _, value = content.partition(":")
                if key.strip().isidentifier():
                    last_key = key.strip()
                    header[last_key] = value.strip()
                    continue
            if last_key and content:
                header[last_key] += " " + content
        elif line.strip():
            body.append(line)
    if not body:
        raise TableError(f"{path}: tissue-depth table has no rows")
    reader = csv.DictReader(body)
    fields = reader.fieldnames or []
    key_col = "base" if "base" in fields else "id" if "id" in fields else None
    if key_col is None:
        raise TableError(f"{path}: needs a 'base' or 'id' column, got columns {fields}")
    data_cols = [c for c in fields if c in {f"{s}_{b}" for s in SEXES for b in BUILDS} or c == "depth_mm"]
    if not data_cols:
        raise TableError(f"{path}: needs depth columns (M_slender .. F_obese, or depth_mm), got {fields}")
    values: dict[str, dict[str, float | None]] = {}
    alternatives: dict[str, str] = {}
    sds: dict[str, float] = {}
    for lineno, row in enumerate(reader, start=2):
        key = (row.get(key_col) or "").strip()
        if not key:
            raise TableError(f"{path}: row {lineno} has no {key_col}")
        if key in values:  # two depths for one landmark: which one was meant cannot be guessed
            raise TableError(f"{path}: row {lineno} repeats {key_col} {key!r}; each landmark needs one row")
        cells = {}
        for c in data_cols:
            cell = (row.get(c) or "").strip()
            cells[c] = None if cell == "" else _number(path, lineno, key, c, cell)
        values[key] = cells
        if "sd_mm" in fields and (row.get("sd_mm") or "").strip():
            sds[key] = _number(path, lineno, key, "sd_mm", row["sd_mm"].strip())
        if row.get("alternatives"):
            alternatives[key] = row["alternatives"]
    return DepthTable(name, header, values, alternatives, hashlib.sha256(raw).hexdigest(), str(path), sds=sds)


def _number(path: Path, lineno: int, key: str, column: str, cell: str) -> float:
    try:
        v = float(cell)
    except ValueError:
        raise TableError(f"{path}: row {lineno} ({key}) column {column}: {cell!r} is not a number") from None
    if not 0.0 <= v <= 60.0:
        raise TableError(f"{path}: row {lineno} ({key}) column {column}: {v} mm is outside 0-60 mm")
    return v


def _fallbacks(file: str = "fallbacks.csv") -> dict[str, tuple[str, str]]:
    path = resource_path("tables", file)
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    out = {}
    for row in csv.DictReader(rows):
        kind, _, source = row["rule"].partition(":")
        if kind == "from":
            out[row["base"]] = (source, row["reason"])
    return out


def load_table(name: str = "rhine1984", *, csv_path: str | Path | None = None) -> DepthTable:
    """A shipped table by name (``rhine1984``, ``ttable2023``) or a user's CSV file (`csv_path` wins)."""
    if csv_path is not None:
        table = _parse(Path(csv_path), Path(csv_path).stem)
    else:
        if name not in SHIPPED:
            raise TableError(f"unknown table {name!r}; shipped tables: {', '.join(SHIPPED)} "
                             "(or give your own CSV, `table_csv`)")
        table = _parse(resource_path("tables", SHIPPED[name]), name)
        table.fallbacks = _fallbacks(table.header.get("fallbacks", "fallbacks.csv"))
        return table
    table.fallbacks = _fallbacks()
    return table
