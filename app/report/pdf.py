"""`report.pdf` of `facerecon evaluate`: the report's content on numbered A4 pages, laid out by Qt off-screen.

The layout runs in a child process (``python -m facerecon.report.pdf``, the content pickled on its stdin). Qt must
own the main thread of the process it runs in, and it aborts the whole process when it cannot start; in a child,
neither constrains the caller (a dask worker thread in `validate`, the test session), and a failure becomes one
RuntimeError. This module imports no VTK, so the child starts in a fraction of a second.
"""

from __future__ import annotations

import html
import pickle
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from facerecon.volume.files import atomic_write_bytes

# Qt's rich-text engine knows a subset of CSS (no flex, no max-width); sizes are in points, for print.
PRINT_CSS = """
h1{font-size:15pt} h2{font-size:11.5pt;margin-top:12px;margin-bottom:4px}
.note{color:#555555;font-size:7.5pt} .big{font-size:26pt;font-weight:bold}
table.data th{background-color:#eeeeee} table.data td,table.data th{padding:1px 6px}
.bad{background-color:#fde2e2;color:#8a1010} code{font-size:6.5pt} pre{font-size:6.5pt}
.prov th{text-align:left;padding-right:8px} td{padding-right:6px}
"""
MARGIN_MM, FOOTER_MM = 15.0, 10.0
# The text area (A4 less the margins and the footer: 180 x 257 mm) in the layout's units, 96 per inch. Each laid-out
# page is scaled onto the PDF's page, so widths given in these units land where they are meant to.
PAGE_WIDTH_PX = round((210 - 2 * MARGIN_MM) / 25.4 * 96)
PAGE_HEIGHT_PX = round((297 - 2 * MARGIN_MM - FOOTER_MM) / 25.4 * 96)
# The child that lays the PDF out (replaced by a failing command in the tests).
CHILD = (sys.executable, "-m", "facerecon.report.pdf")


@dataclass
class ReportContent:
    """What both the page and the PDF show: renders (PNG bytes), drawings (SVG text) and blocks of HTML."""

    title: str
    headline: str  # reconstruction -> truth, % within 2.5 mm
    figures: str
    truth_headline: str
    truth_figures: str
    explain: str
    limits: str
    heat: bytes
    bar: str
    superimposition: str
    sup: bytes
    profile: str
    profile_note: str
    histogram: str
    histogram_note: str
    regions: str
    regions_note: str
    landmarks: str
    provenance: str
    uncertainty: bytes | None = None  # the SD map (front, left, oblique), when the table gives SDs
    uncertainty_bar: str = ""
    uncertainty_note: str = ""
    face: bytes | None = None  # the head in its colours with its eyes (front, left, oblique), when the folder has them
    face_note: str = ""


def write_pdf(path: str | Path, content: ReportContent, *, timeout_s: float = 120.0) -> Path:
    """Write `content` as an A4 PDF at `path` in a child process, which lays it out in memory and then writes it
    through a temporary file and a rename.

    Raises RuntimeError with the child's own one-line reason when it fails, crashes or times out (a normal run
    takes well under a second)."""
    path = Path(path)
    try:
        proc = subprocess.run(CHILD, input=pickle.dumps((str(path), content)), capture_output=True,
                              timeout=timeout_s, check=False)  # fmt: skip
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"Qt took more than {timeout_s:g} s to lay the PDF out") from exc
    except OSError as exc:
        raise RuntimeError(f"the PDF process could not start ({exc})") from exc
    if proc.returncode != 0:
        lines = proc.stderr.decode("utf-8", "replace").strip().splitlines()
        raise RuntimeError(lines[-1] if lines else f"the PDF process ended with code {proc.returncode}")
    return path


def _svg_image(svg: str, scale: float = 3.0):
    """An SVG drawing rasterised on white at `scale` times its own size."""
    from PyQt6.QtCore import QByteArray, Qt
    from PyQt6.QtGui import QImage, QPainter
    from PyQt6.QtSvg import QSvgRenderer

    renderer = QSvgRenderer(QByteArray(svg.encode("utf-8")))
    if not renderer.isValid():
        raise RuntimeError("an SVG figure of the report could not be read")
    size = renderer.defaultSize()
    image = QImage(int(size.width() * scale), int(size.height() * scale), QImage.Format.Format_RGB32)
    image.fill(Qt.GlobalColor.white)
    painter = QPainter(image)
    renderer.render(painter)
    painter.end()
    return image


def _body(content: ReportContent, png, svg) -> str:
    """The PDF's HTML: the page's content in tables instead of flex boxes; `png`/`svg` turn a figure into an <img>."""
    c = content
    half = PAGE_WIDTH_PX // 2 - 8
    return f"""<html><body>
<h1>{html.escape(c.title)}</h1>
<p class="note">Reconstruction compared with the true skin surface of the same CT, over the face region derived from
the skull landmarks. All distances in mm.</p>
<table width="100%" cellspacing="0" cellpadding="4"><tr>
<td width="50%" valign="top"><span class="big">{c.headline}</span><br>of the face within ±2.5 mm of the true skin
{c.figures}</td>
<td width="50%" valign="top"><b>true skin → reconstruction</b><br><span style="font-size:16pt;font-weight:bold">
{c.truth_headline}</span> within ±2.5 mm{c.truth_figures}</td></tr></table>
<p>{c.explain}</p>
<h2>What limits this result</h2><p>{c.limits}</p>
{"<h2>The reconstructed face</h2>" + png("face.png", c.face, PAGE_WIDTH_PX) + f'<p class="note">{c.face_note}</p>'
 if c.face else ""}
<h2>Heat map of the signed distance</h2>
{png("heat.png", c.heat, PAGE_WIDTH_PX)}<br>{svg("bar.png", c.bar, PAGE_WIDTH_PX)}
<h2>Uncertainty from the tissue-depth table</h2>
{png("uncertainty.png", c.uncertainty, PAGE_WIDTH_PX) + "<br>" + svg("sdbar.png", c.uncertainty_bar, PAGE_WIDTH_PX)
 if c.uncertainty else ""}<p class="note">{c.uncertainty_note}</p>
<h2 style="page-break-before:always">Superimposition</h2>
{png("superimposition.png", c.sup, PAGE_WIDTH_PX)}<p class="note">{c.superimposition}</p>
<table width="100%" cellspacing="0" cellpadding="0"><tr>
<td width="50%" valign="top"><h2>Mid-sagittal profile</h2>{svg("profile.png", c.profile, half)}
<p class="note">{c.profile_note}</p></td>
<td width="50%" valign="top"><h2>Distribution of the signed distance</h2>{svg("histogram.png", c.histogram, half)}
<p class="note">{c.histogram_note}</p></td></tr></table>
<h2>Regions</h2>{c.regions}<p class="note">{c.regions_note}</p>
<h2>Landmarks: table depth vs measured depth</h2>{c.landmarks}
<h2>Provenance</h2>{c.provenance}
</body></html>"""


def layout_pdf(path: Path, content: ReportContent) -> Path:
    """Lay `content` out with Qt's rich-text engine, paint it page by page with a footer, and write it to `path`.

    Runs Qt in this process: call it from a process's main thread (the child of :func:`write_pdf`)."""
    from PyQt6.QtCore import QBuffer, QByteArray, QIODevice, QMarginsF, QRectF, QSizeF, Qt, QUrl
    from PyQt6.QtGui import QAbstractTextDocumentLayout as Layout
    from PyQt6.QtGui import QFont, QFontInfo, QImage, QPageLayout, QPageSize, QPainter, QPdfWriter, QTextDocument
    from PyQt6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication(["facerecon", "-platform", "offscreen"])  # noqa: F841 - kept alive
    if not QFontInfo(QFont("DejaVu Sans", 8)).family():  # no font at all (only aliases): pages without any text
        raise RuntimeError("Qt finds no fonts (on Debian: apt-get install fonts-dejavu-core)")
    images: dict[str, QImage] = {}

    def png(name: str, data: bytes, width: int) -> str:
        image = QImage()
        if not image.loadFromData(data, "PNG"):
            raise RuntimeError(f"the {name} render of the report could not be read")
        images[name] = image
        return f'<img src="{name}" width="{min(width, PAGE_WIDTH_PX)}">'

    def svg(name: str, text: str, width: int) -> str:
        images[name] = _svg_image(text)
        return f'<img src="{name}" width="{min(width, PAGE_WIDTH_PX)}">'

    doc = QTextDocument()
    doc.setDefaultFont(QFont("DejaVu Sans", 8))
    doc.setDefaultStyleSheet(PRINT_CSS)
    body = _body(content, png, svg)
    for name, image in images.items():
        doc.addResource(QTextDocument.ResourceType.ImageResource.value, QUrl(name), image)
    doc.setHtml(body)
    doc.setDocumentMargin(0)
    doc.setPageSize(QSizeF(PAGE_WIDTH_PX, PAGE_HEIGHT_PX))  # paginated: Qt adds no margins of its own

    data = QByteArray()
    buffer = QBuffer(data)
    buffer.open(QIODevice.OpenModeFlag.WriteOnly)
    writer = QPdfWriter(buffer)
    writer.setTitle(content.title)
    writer.setCreator("facerecon")
    writer.setResolution(96)
    writer.setPageSize(QPageSize(QPageSize.PageSizeId.A4))
    writer.setPageMargins(QMarginsF(MARGIN_MM, MARGIN_MM, MARGIN_MM, MARGIN_MM), QPageLayout.Unit.Millimeter)
    painter = QPainter(writer)  # origin: the top left of the area inside the margins
    scale = writer.width() / PAGE_WIDTH_PX
    footer_px = FOOTER_MM / 25.4 * writer.resolution()
    band = QRectF(0, writer.height() - footer_px, writer.width(), footer_px)
    pages = doc.pageCount()
    for page in range(pages):
        if page:
            writer.newPage()
        painter.save()
        painter.scale(scale, scale)
        painter.translate(0, -page * PAGE_HEIGHT_PX)
        context = Layout.PaintContext()
        context.clip = QRectF(0, page * PAGE_HEIGHT_PX, PAGE_WIDTH_PX, PAGE_HEIGHT_PX)
        painter.setClipRect(context.clip)
        doc.documentLayout().draw(painter, context)
        painter.restore()
        painter.setFont(QFont("DejaVu Sans", 7))
        bottom = Qt.AlignmentFlag.AlignBottom
        painter.drawText(band, int(Qt.AlignmentFlag.AlignLeft | bottom), content.title)
        painter.drawText(band, int(Qt.AlignmentFlag.AlignRight | bottom), f"page {page + 1} of {pages}")
    if not painter.end() or data.isEmpty():
        raise RuntimeError(f"Qt could not lay out {path.name}")
    del painter, writer  # the PDF is complete once the painter has ended
    buffer.close()
    atomic_write_bytes(path, [bytes(data)])
    return path


if __name__ == "__main__":  # the child of write_pdf
    target, report = pickle.loads(sys.stdin.buffer.read())
    try:
        layout_pdf(Path(target), report)
    except RuntimeError as exc:
        sys.exit(str(exc))
