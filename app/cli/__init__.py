"""The `facerecon` command line: arguments in, a job (:mod:`facerecon.jobs`: session steps and the records they
write) run, its figures printed. Errors print as one line ``facerecon: error: ...`` with exit status 2; the
core's parameter names in messages are shown as the flags that set them."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from facerecon import __version__
from facerecon.fitting.colour import DEFAULT_COLOURS, Colours, parse_hsv
from facerecon.fitting.expressions import PRESETS
from facerecon.fitting.face_model import FACE_MODELS
from facerecon.fitting.tables import SHIPPED
from facerecon.session import DEMO_EXCLUDE, FaceReconError
from facerecon.volume.files import readable

#: The core names parameters as the Python API spells them (in backquotes); the command line shows its flags.
FLAGS = {"`series_uid`": "--series", "`skin_hu`": "--skin-hu", "`bone_hu`": "--bone-hu", "`landmarks`": "--landmarks",
         "`table_csv`": "--table-csv", "`exclude`": "--exclude", "`direction_overrides`": "--direction",
         "`normal_radius_mm`": "--normal-radius"}


class CliError(FaceReconError):
    """A user-facing error of the command line itself: printed as one line, exit code 2."""


def say(text: str, *, file=None) -> None:
    """Print one line; file names the locale cannot decode are shown as UTF-8 (:func:`readable`)."""
    print(readable(text), file=file or sys.stdout)


def flags(text: str) -> str:
    """`text` with the core's parameter names replaced by this command line's flags."""
    for name, flag in FLAGS.items():
        text = text.replace(name, flag)
    return text


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _direction(text: str) -> tuple[str, tuple[float, float, float]]:
    name, _, vec = text.partition("=")
    try:
        xyz = tuple(float(c) for c in vec.split(","))
    except ValueError:
        xyz = ()
    if not name or len(xyz) != 3 or not any(xyz) or not all(math.isfinite(c) for c in xyz):
        raise argparse.ArgumentTypeError(f"expected ID=X,Y,Z with a finite non-zero LPS vector, got {text!r}")
    return name, xyz  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facerecon",
        description="Forensic facial reconstruction from CT (Kähler, Haber & Seidel 2003 and beyond).",
    )
    parser.add_argument("--version", action="version", version=f"facerecon {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    ex = sub.add_parser("extract", help="skin and skull surfaces from a CT (DICOM folder, .mha, .nrrd, .nii)")
    ex.add_argument("input", type=Path, help="DICOM folder or file, .mha/.mhd, .nrrd/.nhdr, .nii/.nii.gz")
    ex.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    ex.add_argument("--series", metavar="UID", help="DICOM SeriesInstanceUID to use (default: largest CT series)")
    ex.add_argument("--skin-hu", type=float, help="skin iso-level in HU (default: from the histogram)")
    ex.add_argument("--bone-hu", type=float, help="bone iso-level in HU (default: from the histogram)")
    ex.add_argument("--triangles", type=_positive_int, default=None, help="decimation target per surface (200000)")
    ex.add_argument("--smooth", type=_non_negative_int, default=0, help="windowed-sinc iterations (default 0)")
    ex.add_argument("--no-preview", action="store_true", help="skip preview.png")

    lm = sub.add_parser("landmarks", help="automatic skull landmarks with confidences (no clicks)")
    lm.add_argument("input", type=Path, help="the CT (DICOM folder or file, .mha, .nrrd, .nii) or an extract folder")
    lm.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    lm.add_argument("--series", metavar="UID", help="DICOM SeriesInstanceUID to use")
    lm.add_argument("--no-render", action="store_true", help="skip landmarks.png")

    rc = sub.add_parser("reconstruct", help="fit the template head to a CT's skull from its landmarks")
    rc.add_argument("input", type=Path, help="the CT (DICOM folder or file, .mha, .nrrd, .nii)")
    rc.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    rc.add_argument("--landmarks", type=Path,
                    help="skull landmarks, 3D Slicer markups JSON (.mrk.json); default: placed automatically")
    rc.add_argument("--guides", type=Path, help="hint guides (guides.json: nasal aperture, spine, canines, CEJ); "
                    "default: measured with the automatic landmarks, or none with --landmarks")
    rc.add_argument("--table", default="rhine1984", choices=tuple(SHIPPED),
                    help="shipped tissue-depth table: rhine1984 (Rhine & Moore 1984, by sex and build; the default) "
                         "or ttable2023 (the 2023 T-Table: pooled adult means with SDs, sex and build do not apply)")
    rc.add_argument("--table-csv", type=Path, help="your own tissue-depth table (CSV; overrides --table)")
    rc.add_argument("--sex", choices=("F", "M"), default="F", help="table column: sex (default F)")
    rc.add_argument("--build", choices=("slender", "normal", "obese"), default="normal", help="table column: build")
    rc.add_argument("--exclude", default="", help="comma-separated landmark ids to leave out, e.g. spm2,sbm2")
    rc.add_argument("--no-fallback", action="store_true", help="a landmark without a table value is an error")
    rc.add_argument("--depths-from-ct", action="store_true",
                    help="VALIDATION ONLY: measure each landmark's depth on this CT's own skin along the fit's "
                         "direction and fit with those (perfect depths: what the method reaches when the table is "
                         "right; never for casework)")
    rc.add_argument("--face-model", choices=FACE_MODELS, default="none",
                    help="statistical face prior fitted before the warp: none (the template's own shape; the "
                         "default) or ict (the template's 100 identity modes, regularised by the evidence)")
    rc.add_argument("--no-extra", action="store_true", help="no automatic extra landmarks (paper section 4.2)")
    rc.add_argument("--no-hints", action="store_true", help="ignore the guides (paper section 4.3)")
    rc.add_argument("--nose-tip", choices=("krogman", "rynn2010"), default="rynn2010",
                    help="nose tip rule (default rynn2010: Rynn et al. 2010; krogman: the paper's)")
    rc.add_argument("--mouth", choices=("paper", "stephan2003"), default="paper", help="mouth width rule")
    rc.add_argument("--normal-radius", type=float, default=5.0, help="mm over which skull normals are averaged")
    rc.add_argument("--direction", action="append", default=[], metavar="ID=X,Y,Z", type=_direction,
                    help="depth direction of one landmark in LPS instead of the skull normal (repeatable)")
    rc.add_argument("--series", metavar="UID", help="DICOM SeriesInstanceUID to use")
    rc.add_argument("--no-preview", action="store_true", help="skip preview.png")
    _expression_arguments(rc)
    for part, default in (("skin", DEFAULT_COLOURS.skin), ("lip", DEFAULT_COLOURS.lips),
                          ("brow", DEFAULT_COLOURS.brows), ("iris", DEFAULT_COLOURS.iris)):  # fmt: skip
        rc.add_argument(f"--{part}-color", metavar="H,S,V", default=",".join(f"{x:g}" for x in default),
                        help=f"{part} colour in the texture and the glb: hue (degrees), saturation, value (0-1); "
                             f"default %(default)s")  # fmt: skip

    po = sub.add_parser("pose", help="the head of a reconstruction folder with expressions, without refitting")
    po.add_argument("folder", type=Path, help="a reconstruction folder (written by facerecon reconstruct)")
    _expression_arguments(po)

    ev = sub.add_parser("evaluate", help="compare a reconstruction with the true skin of its CT")
    ev.add_argument("folder", type=Path, help="a reconstruction folder (written by facerecon reconstruct)")
    ev.add_argument("--truth", type=Path, help="the CT holding the true face (default: the one reconstructed)")

    va = sub.add_parser("validate", help="reconstruct and evaluate many CTs: one row per case and a summary")
    va.add_argument("inputs", type=Path, nargs="+", metavar="INPUT", help="CTs (DICOM folders or volume files)")
    va.add_argument("--out", type=Path, required=True, help="output folder: cases.csv, summary.json, one per case")
    va.add_argument("--landmarks-dir", type=Path, help="folder with <case>.mrk.json (and <case>.guides.json); "
                    "cases without one are landmarked automatically")
    va.add_argument("--table", default="rhine1984", choices=tuple(SHIPPED), help="shipped tissue-depth table")
    va.add_argument("--depths-from-ct", action="store_true", help="VALIDATION ONLY: perfect depths (see reconstruct); "
                    "each row also gives the table's fit (table_within_2_5mm_pct)")
    va.add_argument("--face-model", choices=FACE_MODELS, default="none", help="face prior (see reconstruct)")
    va.add_argument("--sex", choices=("F", "M"), default="F")
    va.add_argument("--build", choices=("slender", "normal", "obese"), default="normal")
    va.add_argument("--workers", type=_positive_int, help="worker processes (default: one per core)")
    va.add_argument("--scheduler", metavar="ADDRESS", help="run on an existing dask.distributed scheduler")

    gu = sub.add_parser("gui", help="the workstation: linked slice and 3D views, landmarks, live fitting, comparison")
    gu.add_argument("input", type=Path, nargs="?",
                    help="a CT (DICOM folder or file, .mha, .nrrd, .nii) or a case folder")
    gu.add_argument("--landmarks", type=Path, help="skull landmarks to start from (.mrk.json or .fcsv); default: "
                    "placed automatically in the background")
    gu.add_argument("--case", type=Path, metavar="DIR", help="keep the case in DIR: written when opened, autosaved "
                    "after every change (reopen with facerecon gui DIR)")
    gu.add_argument("--screenshot", type=Path, metavar="PNG", help="open, wait for the background steps, write a "
                    "PNG of the whole window and exit")

    de = sub.add_parser("demo", help="the main job on the bundled sample CT (Visible Human Female head)")
    de.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")

    be = sub.add_parser("bench", help="time the pipeline on the real VHF series and compare with references")
    be.add_argument("--json", type=Path, help="write the figures to this JSON file")
    be.add_argument("--data", type=Path, help="the shared data folder (default: ../shared/data)")
    be.add_argument("--repeat", type=_positive_int, default=3, help="runs per timing; the median is reported")
    return parser



def _run(label: str, fn, *args, **kwargs):
    """Run a job with a terminal progress line (drawn on a TTY only)."""
    from facerecon.cli.progress import TerminalProgress

    progress = TerminalProgress(label)
    try:
        return fn(*args, progress=progress, **kwargs)
    finally:
        progress.done()


def _cmd_extract(args: argparse.Namespace) -> int:
    from facerecon import jobs
    from facerecon.session import Case, ExtractChoice

    choice = ExtractChoice(series_uid=args.series, skin_hu=args.skin_hu, bone_hu=args.bone_hu,
                           smooth_iterations=args.smooth,
                           **({"target_triangles": args.triangles} if args.triangles else {}))  # fmt: skip
    case = Case.open(args.input, extract=choice)
    record = _run("extract", jobs.extract, case, args.out, preview=not args.no_preview)
    print_extract(record, args.out, preview=not args.no_preview)
    return 0


def print_extract(record: dict, out: Path, *, preview: bool) -> None:
    th = record["thresholds"]
    unit = "HU" if record["volume"]["values"] == "HU" else "(scanner units)"
    say(f"skin  {record['skin']['triangles']:>8,} triangles at {th['skin_hu']:.0f} {unit} "
          f"({flags(th['skin_method'])})")  # fmt: skip
    say(f"skull {record['skull']['triangles']:>8,} triangles at {th['bone_hu']:.0f} {unit} "
          f"({flags(th['bone_method'])})")  # fmt: skip
    o = record.get("orientation")
    if o:
        say(f"head vs scanner axes: pitch {o['pitch_deg']:+.1f}, roll {o['roll_deg']:+.1f}, "
            f"yaw {o['yaw_deg']:+.1f} deg (reference skull fit; axes {o['axes']})")  # fmt: skip
    from facerecon.session.records import left_out as what_was_left_out

    left_out = what_was_left_out(record)
    if left_out:
        say(f"left out: {'; '.join(left_out)}")
    for warning in record["volume"]["meta"].get("warnings", []):
        say(f"warning: {flags(warning)}")
    other = ", other_bone.ply" if "other_bone.ply" in record.get("outputs", {}) else ""
    say(f"wrote {out}/skin.ply, skull.ply{other}, extract.json" + (", preview.png" if preview else ""))
    say(f"total {record['timings_s']['total']:.1f} s")


def _cmd_landmarks(args: argparse.Namespace) -> int:
    from facerecon import jobs
    from facerecon.fitting.autolandmarks import LOW_CONFIDENCE

    case, source, t_read = jobs.open_for_landmarks(args.input, series_uid=args.series)
    record = _run("landmarks", jobs.landmarks, case, args.out, source=source or None, render=not args.no_render)
    if t_read:
        record["timings_s"]["read_extract_folder"] = round(t_read, 3)
    lms = record["landmarks"]
    defined = [n for n, v in lms.items() if v["status"] == "defined"]
    o = record["orientation"]
    say(f"{len(defined)} of {len(lms)} landmarks placed; undefined (not in the scan): "
          f"{', '.join(record['undefined']) or 'none'}")  # fmt: skip
    say(f"low confidence (< {LOW_CONFIDENCE:g}, check these): {', '.join(record['low_confidence']) or 'none'}")
    say(f"head vs scanner axes: pitch {o['pitch_deg']:+.1f}, roll {o['roll_deg']:+.1f}, yaw {o['yaw_deg']:+.1f} deg "
          f"({o['anterior_from']})")  # fmt: skip
    say(f"wrote {args.out}/" + ", ".join(record["outputs"]))
    say(f"total {record['timings_s']['total']:.1f} s (detection {record['timings_s']['detect']:.1f} s)")
    return 0


def _reconstruct_case(args: argparse.Namespace):
    from facerecon.fitting.hints import HintOptions
    from facerecon.session import Case, ExtractChoice, FitChoice, TableChoice

    table = TableChoice(table=args.table, sex=args.sex, build=args.build, csv=args.table_csv,
                        exclude=tuple(e.strip() for e in args.exclude.split(",") if e.strip()),
                        allow_fallback=not args.no_fallback)  # fmt: skip
    fit = FitChoice(hints=None if args.no_hints else HintOptions(nose_tip=args.nose_tip, mouth=args.mouth),
                    extra_landmarks=not args.no_extra, normal_radius_mm=args.normal_radius,
                    direction_overrides=tuple(args.direction), depths_from_ct=args.depths_from_ct,
                    face_model=args.face_model)  # fmt: skip
    return Case.open(args.input, extract=ExtractChoice(series_uid=args.series), table=table, fit=fit)


def _expression_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--expression", action="append", default=[], choices=tuple(PRESETS), metavar="NAME",
                        help="also write reconstruction_NAME.ply with this expression (repeatable): "
                             + ", ".join(PRESETS))  # fmt: skip
    parser.add_argument("--expression-au", metavar="AU=W,...", default="",
                        help="an expression of FACS action units, e.g. AU12=0.8,AU6=0.5 (reconstruction_custom.ply)")
    parser.add_argument("--expression-shape", metavar="SHAPE=W,...", default="",
                        help="... and/or of the model's shapes, e.g. mouthSmile_L=0.6 (added to --expression-au)")


def _expressions(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """The expressions asked for, each as shape weights (name -> {shape: weight}); errors before any CT is read."""
    from facerecon.fitting.expressions import parse_weights, shipped_expressions
    from facerecon.fitting.template import load_template
    from facerecon.session.records import CUSTOM_EXPRESSION

    if not (args.expression or args.expression_au or args.expression_shape):
        return {}
    ex = shipped_expressions(len(load_template().mesh.vertices))
    out = {name: ex.shape_weights(name) for name in args.expression}
    if args.expression_au or args.expression_shape:
        out[CUSTOM_EXPRESSION] = ex.shape_weights(au=parse_weights(args.expression_au, "--expression-au"),
                                                  shapes=parse_weights(args.expression_shape, "--expression-shape"))
    return out


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from facerecon import jobs

    expressions = _expressions(args)
    colours = Colours(parse_hsv(args.skin_color, "--skin-color"), parse_hsv(args.lip_color, "--lip-color"),
                      parse_hsv(args.brow_color, "--brow-color"), parse_hsv(args.iris_color, "--iris-color"))
    case = _reconstruct_case(args)
    record = _run("reconstruct", jobs.reconstruct, case, args.out, landmarks_file=args.landmarks,
                  guides_file=args.guides, preview=not args.no_preview, expressions=expressions,
                  colours=colours)  # fmt: skip
    print_reconstruction(record, args.out, preview=not args.no_preview)
    for name in expressions:
        say(f"wrote {args.out}/reconstruction_{name}.ply (expression {name})")
    return 0


def _cmd_pose(args: argparse.Namespace) -> int:
    from facerecon import jobs

    expressions = _expressions(args)
    if not expressions:
        raise CliError("pose: name an expression (--expression NAME, --expression-au or --expression-shape)")
    made = jobs.pose(args.folder, expressions)
    for name, e in made.items():
        say(f"wrote {args.folder}/{e['file']} (expression {name}: moved up to {e['max_moved_mm']} mm)")
    return 0


def print_reconstruction(record: dict, out: Path, *, preview: bool) -> None:
    from facerecon.fitting.autolandmarks import LOW_CONFIDENCE

    auto = record["landmarks_file"]
    p = record["parameters"]
    if auto.get("automatic"):
        say(f"automatic landmarks: {len(auto['undefined'])} undefined ({', '.join(auto['undefined']) or 'none'}), "
              f"{len(auto['low_confidence'])} below confidence {LOW_CONFIDENCE:g} "
              f"({', '.join(auto['low_confidence']) or 'none'})")
    if record.get("validation_only"):
        say(f"*** {record['validation_only']} ***")
    name = record["table"]["name"]
    columns = ("(pooled: sex and build do not apply)" if "sex_and_build" in record["table"]
               else f"{p['sex']} {p['build']}")  # fmt: skip
    depths = (f"depths measured on this CT ({name} {columns} only where no skin was met)" if p.get("depths_from_ct")
              else f"table {name} {columns}")  # fmt: skip
    say(f"landmarks {len(record['skull_landmarks'])} + extra {record['extra_landmarks']['count']}; {depths}")
    for st in record["skin_skull"]:
        say(f"  after {st['stage']:<16} skin inside bone {st['area_inside_bone_mm2']:>8.0f} mm2, "
              f"max depth {st['max_depth_inside_bone_mm']:.1f} mm")  # fmt: skip
    for note in record["notes"]:
        say(f"note: {flags(note)}")
    v = record["versus_true_skin"]
    say(f"versus the true skin of this CT (face, {v['vertices']} vertices): mean |d| {v['mean_abs_mm']} mm, "
          f"{v['within_2_5mm_pct']} % within 2.5 mm, {v['within_5mm_pct']} % within 5 mm "
          f"(one-directional, vertex-weighted; see reconstruction.json)")  # fmt: skip
    say(f"wrote {out}/reconstruction.ply, .obj (+ .mtl, reconstruction_texture.png), .glb, skull_landmarks.mrk.json, "
          f"skin_targets.mrk.json, reconstruction.json" + (", preview.png" if preview else ""))  # fmt: skip
    say(f"total {record['timings_s']['total']:.1f} s")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from facerecon import jobs

    case, record = jobs.open_reconstruction(args.folder, truth=args.truth)
    metrics, report = _run("evaluate", jobs.evaluate, case, args.folder, record=record)
    print_evaluation(metrics, report, args.folder)
    return 0


def print_evaluation(m: dict, report, folder: Path) -> None:
    if report.pdf_problem:
        say(f"facerecon: {report.pdf_problem}", file=sys.stderr)
    if m.get("validation_only"):
        say(f"*** {m['validation_only']} ***")
    say(f"face, reconstruction -> true skin ({m['sign']}):")
    say(f"  {m['within_2_5mm_pct']:.1f} % within 2.5 mm, {m['within_5mm_pct']:.1f} % within 5 mm, "
          f"mean |d| {m['mean_abs_mm']:.2f} mm, mean signed {m['mean_signed_mm']:+.2f} mm, "
          f"RMS {m['rms_mm']:.2f} mm, Hausdorff {m['hausdorff_mm']:.1f} mm")  # fmt: skip
    t = m["truth_to_reconstruction"]
    say(f"  true skin -> reconstruction: {t['within_2_5mm_pct']:.1f} % within 2.5 mm, "
          f"mean |d| {t['mean_abs_mm']:.2f} mm")  # fmt: skip
    for name, r in m["regions"].items():
        if r.get("n"):
            say(f"  {name:<9} {r['within_2_5mm_pct']:5.1f} % within 2.5 mm, "
                  f"mean signed {r['mean_signed_mm']:+6.2f} mm")  # fmt: skip
    if "decomposition" in m:
        dec = m["decomposition"]
        say(f"error decomposition ({dec['note']}): % within 2.5 mm, table -> perfect depths")
        for name, r in [("face", dec["face"]), *dec["regions"].items()]:
            t, q = r["table"], r["perfect_depths"]
            say(f"  {name:<9} {t['within_2_5mm_pct']:5.1f} % -> {q['within_2_5mm_pct']:5.1f} %, "
                f"mean |d| {t['mean_abs_mm']:.2f} -> {q['mean_abs_mm']:.2f} mm")
    pdf = ", report.pdf" if report.pdf is not None else ""
    say(f"wrote {folder}/metrics.json, error_map.ply, distances.csv, report.html{pdf}")


def _cmd_validate(args: argparse.Namespace) -> int:
    from facerecon.cli.validate import run_validate

    summary = _run("validate", run_validate, args.inputs, args.out, landmarks_dir=args.landmarks_dir, sex=args.sex,
                   build=args.build, table=args.table, depths_from_ct=args.depths_from_ct, face_model=args.face_model,
                   workers=args.workers,
                   scheduler=args.scheduler)  # fmt: skip
    if summary.get("validation_only"):
        say(f"*** {summary['validation_only']} ***")
    say(f"{summary['ok']} of {summary['cases']} cases ok ({summary['parallel']}, {summary['seconds']:.0f} s)")
    if "within_2_5mm_pct" in summary:
        w = summary["within_2_5mm_pct"]
        say(f"within 2.5 mm: mean {w['mean']:.1f} %, median {w['median']:.1f} % (min {w['min']:.1f}, "
              f"max {w['max']:.1f})")  # fmt: skip
    for f in summary["failed"]:
        say(f"failed: {f['case']}: {flags(f['error'])}")
    say(f"wrote {args.out}/cases.csv, summary.json")
    return 0 if summary["ok"] else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    """The main job on the bundled sample, as one case: extract → automatic landmarks → fit → evaluate, each
    step reusing the last; the three folders are the ones `extract`, `reconstruct` and `evaluate` write."""
    from facerecon import jobs
    from facerecon.resources import resource_path
    from facerecon.session import Case, TableChoice

    sample = resource_path("samples", "vhf", "vhf_head_1mm.mha")
    say(f"sample: {sample} (Visible Human Female head CT, public domain; see CREDIT.md beside it)")
    case = Case.open(sample, table=TableChoice(sex="F", exclude=DEMO_EXCLUDE))
    say("step 1/3: extract skin and skull")
    record = _run("extract", jobs.extract, case, args.out / "extract")
    print_extract(record, args.out / "extract", preview=True)
    say("step 2/3: place the skull landmarks automatically and reconstruct the face, Rhine & Moore F normal")
    say(f"  leaving out {','.join(DEMO_EXCLUDE)}: this cadaver has no upper teeth and no molars, so the tissue "
          "depths at these tooth-borne landmarks mean little here (docs/samples/README.md); the paper left out spm2 "
          "and sbm2 too")  # fmt: skip
    out = args.out / "reconstruct"
    record = _run("reconstruct", jobs.reconstruct, case, out)
    print_reconstruction(record, out, preview=True)
    say("step 3/3: compare with the true skin of the same CT")
    metrics, report = _run("evaluate", jobs.evaluate, case, out, record=record)
    print_evaluation(metrics, report, out)
    return 0


def _cmd_gui(args: argparse.Namespace) -> int:
    from facerecon.gui import run

    if args.input is not None and not args.input.exists():
        raise CliError(f"{args.input}: no such file or folder")
    return run(args.input, landmarks=args.landmarks, case_dir=args.case, screenshot=args.screenshot)


def _cmd_bench(args: argparse.Namespace) -> int:
    from facerecon.bench import run_bench

    run_bench(json_path=args.json, data_dir=args.data, repeat=args.repeat)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    for stream in (sys.stdout, sys.stderr):  # a file name the terminal cannot show is escaped, never a crash
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"extract": _cmd_extract, "landmarks": _cmd_landmarks, "reconstruct": _cmd_reconstruct,
                "evaluate": _cmd_evaluate, "validate": _cmd_validate, "demo": _cmd_demo, "gui": _cmd_gui,
                "bench": _cmd_bench, "pose": _cmd_pose}  # fmt: skip
    try:
        return handlers[args.command](args)
    except FaceReconError as exc:
        say(f"facerecon: error: {flags(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = exc.filename or ""  # `say` shows an undecodable name readably
        say(f"facerecon: error: {where}{': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        say("facerecon: interrupted", file=sys.stderr)
        return 130
