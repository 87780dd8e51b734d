"""`facerecon evaluate` writes a self-contained report.html beside metrics.json (bundled sample, end to end)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from facerecon.cli import main
from facerecon.fitting.evaluate import REGIONS
from facerecon.resources import resource_path

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    rc = main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--sex", "F",
               "--landmarks", str(SAMPLE / "skull_landmarks.mrk.json"),
               "--guides", str(SAMPLE / "guides.json")])  # fmt: skip
    assert rc == 0
    assert main(["evaluate", str(out)]) == 0
    return out


def test_report_is_self_contained_and_complete(evaluated):
    page = (evaluated / "report.html").read_text(encoding="utf-8")
    metrics = json.loads((evaluated / "metrics.json").read_text(encoding="utf-8"))
    # self-contained: no external resources, renders embedded
    assert not re.search(r"""(?:src|href)\s*=\s*["']?\s*https?://""", page, re.I)
    assert "<script" not in page.lower()
    assert page.count("data:image/png;base64,") >= 2
    assert page.count("<svg") >= 3
    # the headline, regions, landmarks
    assert f"{metrics['within_2_5mm_pct']:.1f} %" in page
    for name in REGIONS:
        assert f"<td>{name}</td>" in page
    ids = [r["id"] for r in metrics["landmarks"]]
    assert ids and f"<td>{ids[0]}</td>" in page
    assert "What limits this result" in page and metrics["environment"]["facerecon"] in page
    assert len(page.encode("utf-8")) < 5_000_000


def test_cli_mentions_report(evaluated, capsys):
    assert main(["evaluate", str(evaluated)]) == 0
    assert "report.html" in capsys.readouterr().out
