"""`report.html` and `report.pdf` of `facerecon evaluate`: one self-contained page (inline CSS, SVG and base64 PNG
renders) with the headline figures, heat maps, superimposition, mid-sagittal profile, histogram, tables and a
plain-words summary, and the same content as an A4 PDF."""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.fitting.autolandmarks import LOW_CONFIDENCE
from facerecon.fitting.colour import texture_uv
from facerecon.fitting.evaluate import COLOUR_LIMIT_MM, REGIONS, SIGN_NOTE, WITHIN_MM, Evaluation, error_colours
from facerecon.fitting.frame import HeadFrame, head_frame
from facerecon.fitting.landmarks import LandmarkSet, read_markups
from facerecon.fitting.template import load_template
from facerecon.render import (
    BONE_RGB,
    SKIN_RGB,
    add_meshes,
    centre_radius,
    head_meshes,
    panels,
    png_bytes,
    set_view,
    to_pyvista,
)
from facerecon.report.pdf import ReportContent, write_pdf
from facerecon.volume.files import atomic_write_bytes
from facerecon.volume.mesh import Mesh, read_ply, read_ply_colours, read_ply_vertex_property

TRUTH_RGB = (0.35, 0.55, 0.95)
RECON_HEX, TRUTH_HEX = "#d9822b", "#2f6fdb"
DIFF_FLAG_MM = 5.0


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num(value: Any, fmt: str = ".2f", none: str = "–") -> str:
    return none if value is None else format(value, fmt)


# --- renders ---------------------------------------------------------------------------------------------------------


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def render_heat_maps(recon: Mesh, signed: np.ndarray, window_size=(960, 400)) -> bytes:
    """Front, left and oblique views of the reconstruction coloured by signed distance (grey outside the face)."""
    return _three_views(recon, error_colours(signed), window_size)


#: The uncertainty map's colours run from dark (0) through magenta to pale yellow at this SD (mm) and above.
SD_LIMIT_MM = 4.0
SD_STOPS = np.array([[27, 12, 65], [182, 54, 121], [252, 253, 191]], float)


def sd_colours(sd: np.ndarray, limit: float = SD_LIMIT_MM) -> np.ndarray:
    """(N, 3) uint8 sequential colours for per-vertex SDs (mm)."""
    t = np.clip(np.asarray(sd, float) / limit, 0.0, 1.0) * (len(SD_STOPS) - 1)
    k = np.minimum(t.astype(int), len(SD_STOPS) - 2)
    w = (t - k)[:, None]
    return np.rint(SD_STOPS[k] * (1 - w) + SD_STOPS[k + 1] * w).astype(np.uint8)


def render_uncertainty_maps(recon: Mesh, sd: np.ndarray, window_size=(960, 400)) -> bytes:
    """Front, left and oblique views of the reconstruction coloured by the SD of its surface along the normal."""
    return _three_views(recon, sd_colours(sd), window_size)


def _three_views(recon: Mesh, rgb: np.ndarray, window_size) -> bytes:
    views = ("front", "left", "oblique")
    with panels((1, len(views)), window_size) as plotter:
        poly = to_pyvista(recon, normals=False)
        poly.point_data["rgb"] = rgb
        centre, radius = centre_radius(recon)
        for col, view in enumerate(views):
            plotter.subplot(0, col)
            plotter.set_background("#1d232b")
            plotter.add_mesh(poly, scalars="rgb", rgb=True, smooth_shading=True, specular=0.1)
            plotter.add_text(view, font_size=9, color="white")
            set_view(plotter, centre, radius * 0.8, view)
        return png_bytes(plotter.screenshot(return_img=True))


def render_face(recon: Mesh, texture: tuple[np.ndarray, np.ndarray, np.ndarray],
                parts: list[tuple[Mesh, np.ndarray]], window_size=(960, 400)) -> bytes:  # fmt: skip
    """Front, left and oblique: the head with its texture ((uv, face_uv, image)) and its eyes and mouth's
    inside (mesh, RGB)."""
    with panels((1, 3), window_size) as plotter:
        meshes = head_meshes(recon, texture, parts)
        centre, radius = centre_radius(recon)
        for col, view in enumerate(("front", "left", "oblique")):
            plotter.subplot(0, col)
            plotter.set_background("#f4f1ec")
            add_meshes(plotter, meshes)
            set_view(plotter, centre, radius * 0.8, view)
        return png_bytes(plotter.screenshot(return_img=True))


def face_picture(folder: Path, recon: Mesh, record: dict) -> tuple[bytes | None, str]:
    """The head in the colours and with the eyes and the mouth's inside its reconstruction folder keeps
    (``reconstruction_texture.png``, ``eyes.ply``, ``mouth.ply``), with a note on them; (None, "") for a folder
    made before colours were written."""
    tex_path = folder / "reconstruction_texture.png"
    if not tex_path.is_file():
        return None, ""
    from PIL import Image

    template = load_template()
    image = np.asarray(Image.open(tex_path).convert("RGB"))
    eyes_ply = folder / "eyes.ply"
    eyes = [(read_ply(eyes_ply), read_ply_colours(eyes_ply))] if eyes_ply.is_file() else []
    mouth_ply = folder / "mouth.ply"
    mouth = [(read_ply(mouth_ply), read_ply_colours(mouth_ply))] if mouth_ply.is_file() else []
    note = (f"{record.get('outputs', {}).get('reconstruction_texture.png', 'colours of the reconstruction')}; "
            + (f"eyes: {record['outputs']['eyes.ply']}" if eyes and "eyes.ply" in record.get("outputs", {})
               else "no eyes")
            + (f"; mouth: {record['outputs']['mouth.ply']}" if mouth and "mouth.ply" in record.get("outputs", {})
               else ""))  # fmt: skip
    return render_face(recon, (texture_uv(template), template.face_uv, image), eyes + mouth), _e(note)


def render_superimposition(recon: Mesh, truth_skin: Mesh, skull: Mesh, window_size=(960, 520)) -> bytes:
    """Front and left: translucent reconstruction over the (translucent, blue) true skin with the skull inside."""
    with panels((1, 2), window_size) as plotter:
        meshes = [(to_pyvista(skull, normals=False), BONE_RGB, 1.0),
                  (to_pyvista(truth_skin, normals=False), TRUTH_RGB, 0.35),
                  (to_pyvista(recon, normals=False), SKIN_RGB, 0.5)]  # fmt: skip
        centre, radius = centre_radius(recon)
        for col, view in enumerate(("front", "left")):
            plotter.subplot(0, col)
            plotter.set_background("#1d232b")
            for mesh, colour, opacity in meshes:
                plotter.add_mesh(mesh, color=colour, opacity=opacity, smooth_shading=True, specular=0.15)
            plotter.add_text(f"{view}: reconstruction (skin) over true skin (blue), skull", font_size=8, color="white")
            set_view(plotter, centre, radius * 0.85, view)
        return png_bytes(plotter.screenshot(return_img=True))


# --- inline SVG ------------------------------------------------------------------------------------------------------


def _hex(rgb: np.ndarray) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(c) for c in rgb))


def colour_bar_svg(limit: float = COLOUR_LIMIT_MM, width: int = 900) -> str:
    x0, x1, y0, h = 30, width - 30, 22, 18
    values = np.linspace(-limit, limit, 9)
    stops = "".join(f'<stop offset="{(v + limit) / (2 * limit):.3f}" stop-color="{_hex(c)}"/>'
                    for v, c in zip(values, error_colours(values), strict=True))  # fmt: skip
    ticks = []
    for v in np.arange(-limit, limit + 1e-9, 2.5):
        x = x0 + (v + limit) / (2 * limit) * (x1 - x0)
        ticks.append(f'<line x1="{x:.1f}" y1="{y0 + h}" x2="{x:.1f}" y2="{y0 + h + 5}" stroke="#333"/>'
                     f'<text x="{x:.1f}" y="{y0 + h + 18}" text-anchor="middle">{v:+g}</text>')  # fmt: skip
    return (f'<svg class="bar" viewBox="0 0 {width} 76" width="{width}" height="76" xmlns="http://www.w3.org/2000/svg" '
            f'font-size="12" font-family="sans-serif">'
            f'<defs><linearGradient id="ramp" x1="0" x2="1" y1="0" y2="0">{stops}</linearGradient></defs>'
            f'<text x="{x0}" y="14">← blue: reconstruction inside the true skin (too thin)</text>'
            f'<text x="{x1}" y="14" text-anchor="end">red: outside (too thick) →</text>'
            f'<rect x="{x0}" y="{y0}" width="{x1 - x0}" height="{h}" fill="url(#ramp)" stroke="#333"/>'
            f'{"".join(ticks)}<text x="{width / 2}" y="{y0 + h + 34}" text-anchor="middle">signed distance (mm), '
            f"clipped at ±{limit:g} mm; grey = outside the face region</text></svg>")


def sd_bar_svg(limit: float = SD_LIMIT_MM, width: int = 900) -> str:
    x0, x1, y0, h = 30, width - 30, 8, 18
    values = np.linspace(0.0, limit, 9)
    stops = "".join(f'<stop offset="{v / limit:.3f}" stop-color="{_hex(c)}"/>'
                    for v, c in zip(values, sd_colours(values, limit), strict=True))  # fmt: skip
    ticks = "".join(f'<line x1="{x0 + v / limit * (x1 - x0):.1f}" y1="{y0 + h}" x2="{x0 + v / limit * (x1 - x0):.1f}" '
                    f'y2="{y0 + h + 5}" stroke="#333"/><text x="{x0 + v / limit * (x1 - x0):.1f}" y="{y0 + h + 18}" '
                    f'text-anchor="middle">{v:g}</text>' for v in np.arange(0.0, limit + 1e-9, 1.0))  # fmt: skip
    return (f'<svg class="bar" viewBox="0 0 {width} 62" width="{width}" height="62" xmlns="http://www.w3.org/2000/svg" '
            f'font-size="12" font-family="sans-serif"><defs><linearGradient id="sdramp" x1="0" x2="1" y1="0" y2="0">'
            f'{stops}</linearGradient></defs><rect x="{x0}" y="{y0}" width="{x1 - x0}" height="{h}" '
            f'fill="url(#sdramp)" stroke="#333"/>{ticks}<text x="{width / 2}" y="{y0 + h + 34}" text-anchor="middle">'
            f"SD of the surface along its normal (mm), clipped at {limit:g} mm</text></svg>")


def plane_sections(mesh: Mesh, frame: HeadFrame) -> np.ndarray:
    """(S, 2, 2) segments (anterior, superior) where `mesh` crosses the mid-sagittal plane of `frame`."""
    c = frame.coords(mesh.vertices)
    s = c[:, 0]
    tri = mesh.faces
    sv = s[tri]
    cross = (sv.min(1) < 0) & (sv.max(1) >= 0)
    segs = []
    for t in tri[cross]:
        pts = []
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            if (s[a] < 0) != (s[b] < 0):
                u = s[a] / (s[a] - s[b])
                pts.append(c[a, 1:] + u * (c[b, 1:] - c[a, 1:]))
        if len(pts) == 2:
            segs.append(pts)
    return np.array(segs, float).reshape(-1, 2, 2)


def profile_svg(recon: Mesh, truth_skin: Mesh, frame: HeadFrame, bounds: dict | None = None, width: int = 560,
                height: int = 640) -> str:  # fmt: skip
    """Mid-sagittal profile: anterior (right) vs superior (up), in mm about the nasion; cropped to the face region
    (`bounds`: FaceBounds as a dict) with a margin when given, else to the reconstruction."""
    r, t = plane_sections(recon, frame), plane_sections(truth_skin, frame)
    if len(r) == 0:
        return "<p>The reconstruction does not cross the mid-sagittal plane.</p>"
    lo, hi = r.reshape(-1, 2).min(0) - 15, r.reshape(-1, 2).max(0) + 15
    if bounds and all(k in bounds for k in ("back", "top", "bottom")):
        lo = np.maximum(lo, [bounds["back"] - 20, bounds["bottom"] - 20])
        hi = np.minimum(hi, [hi[0], bounds["top"] + 20])
    keep = lambda segs: segs[np.all((segs.mean(1) >= lo) & (segs.mean(1) <= hi), axis=1)]  # noqa: E731
    r, t = keep(r), keep(t)
    span = hi - lo
    m = 50
    scale = min((width - m - 15) / span[0], (height - m - 40) / span[1])
    px = lambda a: m + (a - lo[0]) * scale  # noqa: E731
    py = lambda z: 15 + (hi[1] - z) * scale  # noqa: E731

    def path(segs: np.ndarray) -> str:
        return "".join(f"M{px(a[0]):.1f} {py(a[1]):.1f}L{px(b[0]):.1f} {py(b[1]):.1f}" for a, b in segs)

    grid = []
    for v in np.arange(np.ceil(lo[0] / 20) * 20, hi[0] + 1e-9, 20):
        grid.append(f'<line x1="{px(v):.1f}" y1="{py(hi[1]):.1f}" x2="{px(v):.1f}" y2="{py(lo[1]):.1f}" class="g"/>'
                    f'<text x="{px(v):.1f}" y="{py(lo[1]) + 14:.1f}" text-anchor="middle">{v:g}</text>')  # fmt: skip
    for v in np.arange(np.ceil(lo[1] / 20) * 20, hi[1] + 1e-9, 20):
        grid.append(f'<line x1="{px(lo[0]):.1f}" y1="{py(v):.1f}" x2="{px(hi[0]):.1f}" y2="{py(v):.1f}" class="g"/>'
                    f'<text x="{px(lo[0]) - 4:.1f}" y="{py(v) + 4:.1f}" text-anchor="end">{v:g}</text>')  # fmt: skip
    h = py(lo[1]) + 34
    ymid = (py(hi[1]) + py(lo[1])) / 2
    return (f'<svg viewBox="0 0 {width} {h:.0f}" width="{width}" height="{h:.0f}" xmlns="http://www.w3.org/2000/svg" '
            f'font-size="11" font-family="sans-serif"><style>.g{{stroke:#ddd;stroke-width:1}}</style>{"".join(grid)}'
            f'<path d="{path(t)}" stroke="{TRUTH_HEX}" stroke-width="2" fill="none"/>'
            f'<path d="{path(r)}" stroke="{RECON_HEX}" stroke-width="2" fill="none"/>'
            f'<text x="{(m + px(hi[0])) / 2:.0f}" y="{h - 4:.0f}" text-anchor="middle">'
            "anterior (mm from nasion) →</text>"
            f'<text x="12" y="{ymid:.0f}" transform="rotate(-90 12 {ymid:.0f})" text-anchor="middle">'
            "superior (mm) →</text>"
            f'<rect x="{width - 175}" y="22" width="160" height="44" fill="white" stroke="#999"/>'
            f'<line x1="{width - 165}" y1="36" x2="{width - 140}" y2="36" stroke="{RECON_HEX}" stroke-width="3"/>'
            f'<text x="{width - 134}" y="40">reconstruction</text>'
            f'<line x1="{width - 165}" y1="56" x2="{width - 140}" y2="56" stroke="{TRUTH_HEX}" stroke-width="3"/>'
            f'<text x="{width - 134}" y="60">true skin (CT)</text></svg>')


def histogram_svg(signed: np.ndarray, weights: np.ndarray, width: int = 560, height: int = 300) -> str:
    """Area-weighted histogram of the signed distances (clipped at ±15 mm) with the ±2.5 mm band shaded."""
    ok = ~np.isnan(signed)
    d, w = np.clip(signed[ok], -14.999, 14.999), weights[ok]
    if d.size == 0:
        return "<p>No face vertices.</p>"
    edges = np.arange(-15.0, 15.0 + 1e-9, 0.5)
    hist, _ = np.histogram(d, bins=edges, weights=w)
    pct = 100 * hist / max(w.sum(), 1e-12)
    m, top = 45, max(float(pct.max()), 1e-9) * 1.1
    x = lambda v: m + (v + 15) / 30 * (width - m - 10)  # noqa: E731
    y = lambda p: 10 + (1 - p / top) * (height - 50)  # noqa: E731
    centres = 0.5 * (edges[:-1] + edges[1:])
    colours = error_colours(centres)
    bars = "".join(f'<rect x="{x(a):.1f}" y="{y(p):.1f}" width="{x(b) - x(a) - 0.5:.1f}" height="{y(0) - y(p):.1f}" '
                   f'fill="{_hex(c)}" stroke="#555" stroke-width="0.4"/>'
                   for a, b, p, c in zip(edges[:-1], edges[1:], pct, colours, strict=True))  # fmt: skip
    ticks = "".join(f'<text x="{x(v):.1f}" y="{y(0) + 14:.1f}" text-anchor="middle">{v:+g}</text>'
                    for v in range(-15, 16, 5))  # fmt: skip
    step = 2.0 if top > 8 else 1.0
    yt = "".join(f'<text x="{m - 4}" y="{y(p) + 4:.1f}" text-anchor="end">{p:g}</text>'
                 f'<line x1="{m}" y1="{y(p):.1f}" x2="{width - 10}" y2="{y(p):.1f}" stroke="#eee"/>'
                 for p in np.arange(0, top, step))  # fmt: skip
    return (f'<svg viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
            f'xmlns="http://www.w3.org/2000/svg" font-size="11" font-family="sans-serif">{yt}'
            f'<rect x="{x(-WITHIN_MM):.1f}" y="10" width="{x(WITHIN_MM) - x(-WITHIN_MM):.1f}" height="{y(0) - 10:.1f}" '
            f'fill="#4caf50" fill-opacity="0.15" stroke="#4caf50" stroke-dasharray="4 3"/>'
            f'<text x="{x(0):.1f}" y="22" text-anchor="middle" fill="#2e7d32">±{WITHIN_MM:g} mm</text>{bars}'
            f'<line x1="{m}" y1="{y(0):.1f}" x2="{width - 10}" y2="{y(0):.1f}" stroke="#333"/>{ticks}'
            f'<text x="{(width + m) / 2:.0f}" y="{height - 8}" text-anchor="middle">signed distance (mm; ends clipped '
            f'at ±15) — negative = too thin, positive = too thick</text>'
            f'<text x="12" y="{(height - 40) / 2:.0f}" transform="rotate(-90 12 {(height - 40) / 2:.0f})" '
            f'text-anchor="middle">% of face area</text></svg>')


# --- tables and text -------------------------------------------------------------------------------------------------


def _regions_table(regions: dict[str, dict]) -> str:
    rows = []
    for name in REGIONS:
        r = regions.get(name, {})
        if not r.get("n"):
            rows.append(f"<tr><td>{_e(name)}</td><td>0</td><td colspan=4>no vertices</td></tr>")
            continue
        bad = ' class="bad"' if abs(r["mean_signed_mm"]) > WITHIN_MM else ""
        rows.append(f"<tr><td>{_e(name)}</td><td>{r['n']}</td><td{bad}>{r['mean_signed_mm']:+.2f}</td>"
                    f"<td>{r['mean_abs_mm']:.2f}</td><td>{r['within_2_5mm_pct']:.1f}</td>"
                    f"<td>{r['within_5mm_pct']:.1f}</td></tr>")  # fmt: skip
    return ("<table><thead><tr><th>region</th><th>n</th><th>mean signed (mm)</th><th>mean |d| (mm)</th>"
            f"<th>within 2.5 mm (%)</th><th>within 5 mm (%)</th></tr></thead>{''.join(rows)}</table>")  # fmt: skip


def _decomposition_table(dec: dict | None) -> str:
    """The perfect-depth decomposition (`evaluate` of a `--depths-from-ct` reconstruction), or nothing."""
    if not dec:
        return ""
    rows = [f"<tr><td>{_e(name)}</td><td>{r['table']['within_2_5mm_pct']:.1f}</td>"
            f"<td>{r['perfect_depths']['within_2_5mm_pct']:.1f}</td><td>{r['table']['mean_abs_mm']:.2f}</td>"
            f"<td>{r['perfect_depths']['mean_abs_mm']:.2f}</td></tr>"
            for name, r in [("face", dec["face"]), *dec["regions"].items()]]  # fmt: skip
    return (f"</p><p><b>Error decomposition</b> ({_e(dec['note'])}):</p><table class=\"data\"><thead><tr><th>region"
            "</th><th>table: within 2.5 mm (%)</th><th>perfect depths: within 2.5 mm (%)</th><th>table: mean |d| (mm)"
            f"</th><th>perfect depths: mean |d| (mm)</th></tr></thead>{''.join(rows)}</table><p>")  # fmt: skip


def _landmarks_table(rows: list[dict]) -> str:
    if not rows:
        return "<p>No landmark depths recorded.</p>"
    out = []
    for r in rows:
        diff = r.get("table_minus_measured_mm")
        bad = diff is not None and abs(diff) > DIFF_FLAG_MM
        out.append(f'<tr{" class=bad" if bad else ""}><td>{_e(r["id"])}</td><td>{_num(r.get("table_mm"))}</td>'
                   f'<td>{_num(r.get("measured_mm"))}</td><td>{_num(diff, "+.2f")}</td></tr>')  # fmt: skip
    return ("<table><thead><tr><th>landmark</th><th>table depth (mm)</th><th>measured on CT (mm)</th>"
            f"<th>table − measured (mm)</th></tr></thead>{''.join(out)}</table>"
            f'<p class="note">Highlighted: |table − measured| &gt; {DIFF_FLAG_MM:g} mm. Measured = skull landmark '
            "along its depth direction to the first true-skin hit (– = no hit within 80 mm).</p>")


def _provenance_table(metrics: dict, record: dict) -> str:
    inp = record.get("input", {})
    inputs = metrics.get("inputs", {})
    truth = inputs.get("truth", {}) if isinstance(inputs.get("truth"), dict) else {}
    env = metrics.get("environment", {})
    def hashed(path: Any, sha: Any) -> str:
        return f"{_e(path)}<br><code>{_e(sha)}</code>"

    src = record.get("landmarks_file") or {}
    if src.get("automatic"):
        low = ", ".join(src.get("low_confidence", [])) or "none"
        landmarks = (f"automatic ({_e(src.get('atlas', {}).get('version', '–'))} reference skull); undefined: "
                     f"{_e(', '.join(src.get('undefined', [])) or 'none')}; "
                     f"confidence &lt; {LOW_CONFIDENCE:g}: {_e(low)}")
    else:
        landmarks = hashed(src.get("path", "–"), src.get("sha256", "–"))
    rows = [("CT input (reconstruction)", hashed(inp.get("path", "–"), inp.get("sha256", "–"))),
            ("skull landmarks", landmarks),
            ("true skin from", hashed(truth.get("path", "–"), truth.get("sha256", "–"))),
            ("reconstruction.ply sha256", f"<code>{_e(inputs.get('reconstruction', '–'))}</code>"),
            ("reconstruction.json sha256", f"<code>{_e(inputs.get('reconstruction_record', '–'))}</code>"),
            ("tissue-depth table", _e(record.get("table", {}).get("name", "–"))),
            ("template version", _e(record.get("template", {}).get("version", "–"))),
            ("facerecon version", _e(env.get("facerecon", "–"))),
            ("evaluated (UTC)", _e(env.get("created_utc", "–"))),
            ("distance method", _e(metrics.get("distance_method", "–")))]  # fmt: skip
    body = "".join(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>" for k, v in rows)
    params = html.escape(json.dumps(record.get("parameters", {}), indent=1, sort_keys=True))
    return f'<table class="prov">{body}</table><details open><summary>parameters</summary><pre>{params}</pre></details>'


def limits_text(metrics: dict) -> str:
    """Plain words on what limits the result, generated from the numbers."""
    parts = []
    regions = [(n, r) for n, r in metrics.get("regions", {}).items() if r.get("n")]
    worst = sorted(regions, key=lambda nr: -abs(nr[1]["mean_signed_mm"]))[:3]
    if worst:
        side = lambda v: "too thick" if v > 0 else "too thin"  # noqa: E731
        words = ", ".join(f"{n} ({r['mean_signed_mm']:+.1f} mm, {side(r['mean_signed_mm'])}, "
                          f"{r['within_2_5mm_pct']:.0f} % within 2.5 mm)" for n, r in worst)  # fmt: skip
        parts.append(f"The largest systematic errors are in the {words}.")
    lms = [r for r in metrics.get("landmarks", []) if r.get("table_minus_measured_mm") is not None]
    lms = sorted(lms, key=lambda r: -abs(r["table_minus_measured_mm"]))[:4]
    if lms:
        words = ", ".join(f"{r['id']} (table {r['table_mm']:.1f} vs measured {r['measured_mm']:.1f} mm)" for r in lms)
        big = sum(abs(r["table_minus_measured_mm"]) > DIFF_FLAG_MM for r in metrics.get("landmarks", [])
                  if r.get("table_minus_measured_mm") is not None)  # fmt: skip
        parts.append(f"The tissue-depth table differs most from this individual's measured depths at {words}; "
                     f"{big} landmark(s) differ by more than {DIFF_FLAG_MM:g} mm — a reconstruction built on "
                     "population means cannot be closer than the table is to this person.")
    ms = metrics.get("mean_signed_mm")
    if ms is not None:
        if abs(ms) < 0.5:
            side = "on average neither inside nor outside the true skin"
        elif ms < 0:
            side = "mostly inside the true skin (too thin)"
        else:
            side = "mostly outside the true skin (too thick)"
        parts.append(f"Overall the reconstruction is {side}: mean signed distance {ms:+.2f} mm against a mean |d| of "
                     f"{metrics.get('mean_abs_mm', float('nan')):.2f} mm.")
    measured = [r for r in metrics.get("landmarks", []) if r.get("table_minus_measured_mm") is not None]
    if measured:
        thin = sum(r["table_minus_measured_mm"] < 0 for r in measured)
        if thin > 0.75 * len(measured):
            parts.append(f"Next step: the table is thinner than this person at {thin} of {len(measured)} landmarks, "
                         "so a thicker build (--build obese) or a table matched to body mass (e.g. De Greef et al. "
                         "2006, by BMI) is the first thing to try, before any change to the template.")
        elif thin < 0.25 * len(measured):
            parts.append(f"Next step: the table is thicker than this person at {len(measured) - thin} of "
                         f"{len(measured)} landmarks; try a slimmer build or a table matched to body mass.")
        else:
            parts.append("Next step: the depths scatter both ways around the table's, so the template's shape and "
                         "the landmark placement (see the regions above) limit this result more than the build.")
    return " ".join(parts)


# --- page ------------------------------------------------------------------------------------------------------------

CSS = """
body{font-family:system-ui,sans-serif;margin:24px auto;max-width:980px;color:#222;line-height:1.4}
h1{font-size:1.5em;margin-bottom:.2em}
h2{font-size:1.15em;border-bottom:1px solid #ccc;padding-bottom:3px;margin-top:1.6em}
.head{display:flex;gap:24px;align-items:stretch;flex-wrap:wrap}
.big{font-size:3.4em;font-weight:700;line-height:1} .card{border:1px solid #ccc;border-radius:6px;padding:12px 16px}
.card table td{padding:1px 10px 1px 0} img{max-width:100%;display:block;border-radius:4px}
table{border-collapse:collapse;font-size:.92em} th,td{padding:3px 8px;text-align:left}
table.data th,table.data td{border-bottom:1px solid #e3e3e3} tr.bad td,td.bad{background:#fde2e2;color:#8a1010}
.note{color:#555;font-size:.9em} .two{display:flex;gap:20px;flex-wrap:wrap;align-items:flex-start}
code{font-size:.85em;word-break:break-all} pre{background:#f6f6f6;padding:8px;font-size:.8em;overflow:auto}
.prov th{vertical-align:top;white-space:nowrap}
"""


def _figures(m: dict) -> str:
    keys = [("mean |d|", "mean_abs_mm", ".2f", " mm"), ("mean signed", "mean_signed_mm", "+.2f", " mm"),
            ("RMS", "rms_mm", ".2f", " mm"), ("median |d|", "median_abs_mm", ".2f", " mm"),
            ("95th percentile |d|", "p95_abs_mm", ".2f", " mm"), ("Hausdorff (max |d|)", "hausdorff_mm", ".1f", " mm"),
            ("within 5 mm", "within_5mm_pct", ".1f", " %")]  # fmt: skip
    return "<table>" + "".join(f"<tr><td>{k}</td><td><b>{_num(m.get(key), f)}{u}</b></td></tr>"
                               for k, key, f, u in keys) + "</table>"  # fmt: skip


@dataclass
class Report:
    """What :func:`write_report` wrote: the page, and the PDF or why there is none."""

    html: Path
    pdf: Path | None
    pdf_problem: str | None = None


def write_report(folder: Path, *, evaluation: Evaluation, recon: Mesh, truth_skin: Mesh, skull: Mesh,
                 metrics: dict, record: dict, landmarks: LandmarkSet | None = None) -> Report:  # fmt: skip
    """Write ``folder/report.html`` (self-contained) and ``folder/report.pdf`` (the same content, A4). A PDF that
    cannot be made (Qt fails) is not written, and an older one is removed (it would contradict the new page);
    the returned :class:`Report` says why, and the page is still written."""
    folder = Path(folder)
    if landmarks is None:
        landmarks = read_markups(folder / "skull_landmarks.mrk.json")
    frame = head_frame(landmarks)
    signed = evaluation.recon_signed
    sd = read_ply_vertex_property(folder / "reconstruction.ply", "depth_sd_mm")
    unc = record.get("uncertainty") or {}
    t = metrics.get("truth_to_reconstruction", {})
    parts = ReportContent(
        title=f"facerecon evaluation — {folder.name}"
        + (" — VALIDATION ONLY: depths measured on this CT (perfect depths)" if record.get("validation_only") else ""),
        headline=f"{_num(metrics.get('within_2_5mm_pct'), '.1f')} %",
        figures=_figures(metrics),
        truth_headline=f"{_num(t.get('within_2_5mm_pct'), '.1f')} %",
        truth_figures=_figures(t),
        explain=f"""<b>Sign convention:</b> {_e(SIGN_NOTE)}. Negative numbers mean the reconstructed face lies inside
the real face (the soft tissue is too thin there); positive numbers mean it lies outside (too thick).<br>
<b>Direction:</b> {_e(metrics.get("direction", ""))}. The true skin → reconstruction figures measure the other way
round (every true-skin face point to the reconstruction), signed the same way, so they catch parts of the real face
the reconstruction misses.""",
        limits=_e(limits_text(metrics)),
        heat=render_heat_maps(recon, signed),
        uncertainty=None if sd is None else render_uncertainty_maps(recon, sd),
        uncertainty_bar=sd_bar_svg(),
        uncertainty_note=_e(f"From the table's depth SDs at {unc.get('landmarks')} landmarks: {unc.get('method', '')}; "
                            f"median {unc.get('median_mm')} mm, max {unc.get('max_mm')} mm over the head. Where it is "
                            "large the table says little about this face.")
        if sd is not None else _e(unc.get("why", "no uncertainty map in this reconstruction")),
        bar=colour_bar_svg(),
        superimposition="Skin colour: reconstruction (50 % opaque); blue: true skin from the CT (35 % opaque); "
        "ivory: skull.",
        sup=render_superimposition(recon, truth_skin, skull),
        **dict(zip(("face", "face_note"), face_picture(folder, recon, record), strict=True)),
        profile=profile_svg(recon, truth_skin, frame, metrics.get("face_region", {}).get("bounds_mm")),
        profile_note="Both surfaces cut by the mid-sagittal plane of the head frame (through the nasion, normal to "
        "the left axis); coordinates in mm about the nasion.",
        histogram=histogram_svg(signed, recon.vertex_areas()),
        histogram_note="Face vertices of the reconstruction, weighted by their surface area.",
        regions=_regions_table(metrics.get("regions", {})).replace("<table>", '<table class="data">', 1),
        regions_note=f"Highlighted: |mean signed| &gt; {WITHIN_MM:g} mm."
        + _decomposition_table(metrics.get("decomposition")),
        landmarks=_landmarks_table(metrics.get("landmarks", [])).replace("<table>", '<table class="data">', 1),
        provenance=_provenance_table(metrics, record),
    )
    path = folder / "report.html"
    atomic_write_bytes(path, [_page(parts).encode("utf-8")])
    try:
        return Report(path, write_pdf(folder / "report.pdf", parts))
    except RuntimeError as exc:
        stale = folder / "report.pdf"
        old = stale.exists()
        stale.unlink(missing_ok=True)  # an older PDF would contradict the new page
        return Report(path, None, f"{stale} not written: {exc}" + ("; the older one was removed" if old else ""))


def _page(p: ReportContent) -> str:
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{_e(p.title)}</title><style>{CSS}</style></head><body>
<h1>{_e(p.title)}</h1>
<p class="note">Reconstruction compared with the true skin surface of the same CT, over the face region derived from
the skull landmarks. All distances in mm.</p>
<div class="head">
 <div class="card"><div class="big">{p.headline}</div>
  <div>of the face within ±2.5 mm of the true skin</div>{p.figures}</div>
 <div class="card"><b>true skin → reconstruction</b><br>
  <span style="font-size:1.8em;font-weight:700">{p.truth_headline}</span> within ±2.5 mm
  {p.truth_figures}</div>
</div>
<p>{p.explain}</p>

<h2>What limits this result</h2>
<p>{p.limits}</p>

{"<h2>The reconstructed face</h2>" + _img(p.face, "the reconstructed head in its colours: front, left, oblique")
 + f'<p class="note">{p.face_note}</p>' if p.face else ""}

<h2>Heat map of the signed distance</h2>
{_img(p.heat, "reconstruction coloured by signed distance: front, left, oblique")}
{p.bar}

<h2>Uncertainty from the tissue-depth table</h2>
{_img(p.uncertainty, "reconstruction coloured by the SD of its surface: front, left, oblique") + p.uncertainty_bar
 if p.uncertainty else ""}
<p class="note">{p.uncertainty_note}</p>

<h2>Superimposition</h2>
{_img(p.sup, "translucent reconstruction over the true skin, skull inside: front and left")}
<p class="note">{p.superimposition}</p>

<div class="two">
 <div><h2>Mid-sagittal profile</h2>{p.profile}
  <p class="note">{p.profile_note}</p></div>
 <div><h2>Distribution of the signed distance</h2>{p.histogram}
  <p class="note">{p.histogram_note}</p></div>
</div>

<h2>Regions</h2>
{p.regions}
<p class="note">{p.regions_note}</p>

<h2>Landmarks: table depth vs measured depth</h2>
{p.landmarks}

<h2>Provenance</h2>
{p.provenance}
</body></html>
"""
