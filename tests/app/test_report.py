"""`facerecon evaluate` writes a self-contained report.html and the same report as report.pdf beside metrics.json
(bundled sample, end to end)."""

from __future__ import annotations

import json
import re
import unicodedata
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


def test_pdf_holds_the_same_report(evaluated):
    from pypdf import PdfReader

    path = evaluated / "report.pdf"
    assert path.read_bytes().startswith(b"%PDF-")
    assert not list(evaluated.glob(".report.pdf*"))  # written through a temporary file, nothing left behind
    metrics = json.loads((evaluated / "metrics.json").read_text(encoding="utf-8"))
    reader = PdfReader(path)
    assert 2 <= len(reader.pages) <= 8
    box = reader.pages[0].mediabox
    assert (round(float(box.width)), round(float(box.height))) == (595, 842)  # A4 in points
    # pypdf separates words by tabs and keeps the font's ligatures ("ﬁ"): normalise both.
    text = " ".join(unicodedata.normalize("NFKC", " ".join(p.extract_text() for p in reader.pages)).split())
    assert f"{metrics['within_2_5mm_pct']:.1f} %" in text
    for heading in ("What limits this result", "Superimposition", "Mid-sagittal profile", "Regions",
                    "Landmarks: table depth vs measured depth", "Provenance"):  # fmt: skip
        assert heading in text
    for name in REGIONS:
        assert name in text
    assert all(r["id"] in text for r in metrics["landmarks"])
    assert f"page {len(reader.pages)} of {len(reader.pages)}" in text
    # Renders and drawings are embedded images (heat map, colour bar, superimposition, profile, histogram); no links.
    assert sum(len(page.images) for page in reader.pages) >= 5
    assert not any(list(page.annotations or []) for page in reader.pages)


def test_cli_mentions_report(evaluated, capsys):
    assert main(["evaluate", str(evaluated)]) == 0
    assert "report.html, report.pdf" in capsys.readouterr().out


def test_without_a_pdf_the_page_is_still_written(evaluated, monkeypatch, capsys):
    """When Qt fails (here: a child that exits with Qt's kind of reason), evaluate still succeeds, says so in one
    line and removes the older PDF (it would contradict the new page); nothing half-written is left."""
    import sys

    from facerecon.report import pdf as report_pdf

    assert (evaluated / "report.pdf").exists()
    before = (evaluated / "report.html").stat().st_mtime_ns
    failing = (sys.executable, "-c", "import sys; sys.exit('Qt could not start off-screen (test)')")
    monkeypatch.setattr(report_pdf, "CHILD", failing)
    assert main(["evaluate", str(evaluated)]) == 0
    out = capsys.readouterr()
    assert not (evaluated / "report.pdf").exists() and not list(evaluated.glob(".report.pdf*"))
    assert (evaluated / "report.html").stat().st_mtime_ns > before
    lines = [line for line in out.err.splitlines() if "report.pdf" in line]
    assert len(lines) == 1 and "not written: Qt could not start off-screen (test)" in lines[0]
    assert "older one was removed" in lines[0]
    assert "report.html" in out.out and "report.pdf" not in out.out


def test_pdf_without_fonts_is_refused(tmp_path, monkeypatch):
    """Qt without any font would write pages without text: that is an error, not a PDF."""
    from facerecon.report.pdf import ReportContent, write_pdf

    conf = tmp_path / "fonts.conf"
    conf.write_text(f'<?xml version="1.0"?><fontconfig><dir>{tmp_path / "none"}</dir>'
                    f"<cachedir>{tmp_path / 'cache'}</cachedir></fontconfig>")  # fmt: skip
    monkeypatch.setenv("FONTCONFIG_FILE", str(conf))
    content = ReportContent(*(["x"] * 7), b"", "", "", b"", *(["x"] * 8))
    with pytest.raises(RuntimeError, match="no fonts"):
        write_pdf(tmp_path / "r.pdf", content)
    assert not list(tmp_path.glob("*.pdf")) and not list(tmp_path.glob(".r.pdf*"))
