"""What the variant batteries share: a CT run fully automatically, and the pitch a Frankfort horizontal gives."""

from __future__ import annotations

import numpy as np

from facerecon.session import Case, TableChoice, steps


def run_automatic(path, table: TableChoice) -> Case:
    """Extraction, automatic landmarks, fit and evaluation of the CT at `path`, as `reconstruct` + `evaluate`."""
    case = Case.open(path, table=table)
    steps.detect(case)
    steps.fit(case)
    steps.evaluate(case)
    return case


def frankfort_pitch(or_l, or_r, po_l, po_r) -> float:
    """Pitch (degrees, chin down positive) of the Frankfort horizontal through two orbitales and two porions (LPS),
    as the detector reports it."""
    anterior = 0.5 * (np.asarray(or_l) + np.asarray(or_r) - np.asarray(po_l) - np.asarray(po_r))
    return float(np.degrees(np.arctan2(-anterior[2], -anterior[1])))
