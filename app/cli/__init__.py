"""The `facerecon` command line. Every sub-command calls the same core code as the workstation."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from facerecon import __version__

#: Landmarks the demo leaves out on the bundled sample (tooth-borne, and its jaws are edentulous; see docs/samples).
DEMO_EXCLUDE = "spm2,sbm2,ol"


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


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
    if not name or len(xyz) != 3 or not any(xyz):
        raise argparse.ArgumentTypeError(f"expected ID=X,Y,Z with a non-zero LPS vector, got {text!r}")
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
    rc.add_argument("--table", default="rhine1984", help="shipped tissue-depth table (default rhine1984)")
    rc.add_argument("--table-csv", type=Path, help="your own tissue-depth table (CSV; overrides --table)")
    rc.add_argument("--sex", choices=("F", "M"), default="F", help="table column: sex (default F)")
    rc.add_argument("--build", choices=("slender", "normal", "obese"), default="normal", help="table column: build")
    rc.add_argument("--exclude", default="", help="comma-separated landmark ids to leave out, e.g. spm2,sbm2")
    rc.add_argument("--no-fallback", action="store_true", help="a landmark without a table value is an error")
    rc.add_argument("--no-extra", action="store_true", help="no automatic extra landmarks (paper section 4.2)")
    rc.add_argument("--no-hints", action="store_true", help="ignore the guides (paper section 4.3)")
    rc.add_argument("--nose-tip", choices=("krogman", "rynn2010"), default="krogman", help="nose tip rule")
    rc.add_argument("--mouth", choices=("paper", "stephan2003"), default="paper", help="mouth width rule")
    rc.add_argument("--normal-radius", type=float, default=5.0, help="mm over which skull normals are averaged")
    rc.add_argument("--direction", action="append", default=[], metavar="ID=X,Y,Z", type=_direction,
                    help="depth direction of one landmark in LPS instead of the skull normal (repeatable)")
    rc.add_argument("--series", metavar="UID", help="DICOM SeriesInstanceUID to use")
    rc.add_argument("--no-preview", action="store_true", help="skip preview.png")

    ev = sub.add_parser("evaluate", help="compare a reconstruction with the true skin of its CT")
    ev.add_argument("folder", type=Path, help="a reconstruction folder (written by facerecon reconstruct)")
    ev.add_argument("--truth", type=Path, help="the CT holding the true face (default: the one reconstructed)")

    va = sub.add_parser("validate", help="reconstruct and evaluate many CTs: one row per case and a summary")
    va.add_argument("inputs", type=Path, nargs="+", metavar="INPUT", help="CTs (DICOM folders or volume files)")
    va.add_argument("--out", type=Path, required=True, help="output folder: cases.csv, summary.json, one per case")
    va.add_argument("--landmarks-dir", type=Path, help="folder with <case>.mrk.json (and <case>.guides.json); "
                    "cases without one are landmarked automatically")
    va.add_argument("--sex", choices=("F", "M"), default="F")
    va.add_argument("--build", choices=("slender", "normal", "obese"), default="normal")
    va.add_argument("--workers", type=_positive_int, help="worker processes (default: one per core)")
    va.add_argument("--scheduler", metavar="ADDRESS", help="run on an existing dask.distributed scheduler")

    de = sub.add_parser("demo", help="the main job on the bundled sample CT (Visible Human Female head)")
    de.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")

    be = sub.add_parser("bench", help="time the pipeline on the real VHF series and compare with references")
    be.add_argument("--json", type=Path, help="write the figures to this JSON file")
    be.add_argument("--data", type=Path, help="the shared data folder (default: ../shared/data)")
    be.add_argument("--repeat", type=_positive_int, default=3, help="runs per timing; the median is reported")
    return parser


def _cmd_extract(args: argparse.Namespace, keep: dict | None = None) -> int:
    from facerecon.extract import ExtractOptions, run_extract
    from facerecon.progress import TerminalProgress

    options = ExtractOptions(
        series_uid=args.series,
        skin_hu=args.skin_hu,
        bone_hu=args.bone_hu,
        smooth_iterations=args.smooth,
        preview=not args.no_preview,
        **({"target_triangles": args.triangles} if args.triangles else {}),
    )
    progress = TerminalProgress("extract")
    try:
        record = run_extract(args.input, args.out, options, progress=progress, keep=keep)
    finally:
        progress.done()
    th = record["thresholds"]
    unit = "HU" if record["volume"]["values"] == "HU" else "(scanner units)"
    print(f"skin  {record['skin']['triangles']:>8,} triangles at {th['skin_hu']:.0f} {unit} ({th['skin_method']})")
    print(f"skull {record['skull']['triangles']:>8,} triangles at {th['bone_hu']:.0f} {unit} ({th['bone_method']})")
    for warning in record["volume"]["meta"].get("warnings", []):
        print(f"warning: {warning}")
    print(f"wrote {args.out}/skin.ply, skull.ply, extract.json" + ("" if args.no_preview else ", preview.png"))
    print(f"total {record['timings_s']['total']:.1f} s")
    return 0


def _cmd_landmarks(args: argparse.Namespace) -> int:
    from facerecon.fitting.autolandmarks import LOW_CONFIDENCE
    from facerecon.landmarks import LandmarksJob, run_landmarks
    from facerecon.progress import TerminalProgress

    progress = TerminalProgress("landmarks")
    try:
        record = run_landmarks(LandmarksJob(args.input, args.out, series_uid=args.series, render=not args.no_render),
                               progress=progress)  # fmt: skip
    finally:
        progress.done()
    lms = record["landmarks"]
    defined = [n for n, v in lms.items() if v["status"] == "defined"]
    o = record["orientation"]
    print(f"{len(defined)} of {len(lms)} landmarks placed; undefined (not in the scan): "
          f"{', '.join(record['undefined']) or 'none'}")  # fmt: skip
    print(f"low confidence (< {LOW_CONFIDENCE:g}, check these): {', '.join(record['low_confidence']) or 'none'}")
    print(f"head vs scanner axes: pitch {o['pitch_deg']:+.1f}, roll {o['roll_deg']:+.1f}, yaw {o['yaw_deg']:+.1f} deg "
          f"({o['anterior_from']})")  # fmt: skip
    print(f"wrote {args.out}/" + ", ".join(record["outputs"]))
    print(f"total {record['timings_s']['total']:.1f} s (detection {record['timings_s']['detect']:.1f} s)")
    return 0


def _cmd_reconstruct(args: argparse.Namespace, prepared=None) -> int:
    from facerecon.fitting.hints import HintOptions
    from facerecon.progress import TerminalProgress
    from facerecon.reconstruct import ReconstructJob, run_reconstruct

    job = ReconstructJob(
        input=args.input, out=args.out, landmarks=args.landmarks, guides=args.guides, table=args.table,
        table_csv=args.table_csv, sex=args.sex, build=args.build,
        exclude=tuple(e.strip() for e in args.exclude.split(",") if e.strip()), allow_fallback=not args.no_fallback,
        hints=None if args.no_hints else HintOptions(nose_tip=args.nose_tip, mouth=args.mouth),
        extra_landmarks=not args.no_extra, normal_radius_mm=args.normal_radius, series_uid=args.series,
        direction_overrides=dict(args.direction),
        preview=not args.no_preview,
    )  # fmt: skip
    progress = TerminalProgress("reconstruct")
    try:
        record = run_reconstruct(job, progress=progress, prepared=prepared)
    finally:
        progress.done()
    stages = record["skin_skull"]
    auto = record["landmarks_file"]
    if auto.get("automatic"):
        from facerecon.fitting.autolandmarks import LOW_CONFIDENCE

        print(f"automatic landmarks: {len(auto['undefined'])} undefined ({', '.join(auto['undefined']) or 'none'}), "
              f"{len(auto['low_confidence'])} below confidence {LOW_CONFIDENCE:g} "
              f"({', '.join(auto['low_confidence']) or 'none'})")
    print(f"landmarks {len(record['skull_landmarks'])} + extra {record['extra_landmarks']['count']}; "
          f"table {record['table']['name']} {args.sex} {args.build}")  # fmt: skip
    for st in stages:
        print(f"  after {st['stage']:<16} skin inside bone {st['area_inside_bone_mm2']:>8.0f} mm2, "
              f"max depth {st['max_depth_inside_bone_mm']:.1f} mm")  # fmt: skip
    for note in record["notes"]:
        print(f"note: {note}")
    v = record["versus_true_skin"]
    print(f"versus the true skin of this CT (face, {v['vertices']} vertices): mean |d| {v['mean_abs_mm']} mm, "
          f"{v['within_2_5mm_pct']} % within 2.5 mm, {v['within_5mm_pct']} % within 5 mm "
          f"(one-directional, vertex-weighted; see reconstruction.json)")  # fmt: skip
    print(f"wrote {args.out}/reconstruction.ply, .obj, skull_landmarks.mrk.json, skin_targets.mrk.json, "
          f"reconstruction.json" + ("" if args.no_preview else ", preview.png"))  # fmt: skip
    print(f"total {record['timings_s']['total']:.1f} s")
    return 0


def _cmd_evaluate(args: argparse.Namespace, prepared=None) -> int:
    from facerecon.evaluate import run_evaluate
    from facerecon.progress import TerminalProgress

    progress = TerminalProgress("evaluate")
    try:
        m = run_evaluate(args.folder, truth=args.truth, progress=progress, prepared=prepared)
    finally:
        progress.done()
    print(f"face, reconstruction -> true skin ({m['sign']}):")
    print(f"  {m['within_2_5mm_pct']:.1f} % within 2.5 mm, {m['within_5mm_pct']:.1f} % within 5 mm, "
          f"mean |d| {m['mean_abs_mm']:.2f} mm, mean signed {m['mean_signed_mm']:+.2f} mm, "
          f"RMS {m['rms_mm']:.2f} mm, Hausdorff {m['hausdorff_mm']:.1f} mm")  # fmt: skip
    t = m["truth_to_reconstruction"]
    print(f"  true skin -> reconstruction: {t['within_2_5mm_pct']:.1f} % within 2.5 mm, "
          f"mean |d| {t['mean_abs_mm']:.2f} mm")  # fmt: skip
    for name, r in m["regions"].items():
        if r.get("n"):
            print(f"  {name:<9} {r['within_2_5mm_pct']:5.1f} % within 2.5 mm, "
                  f"mean signed {r['mean_signed_mm']:+6.2f} mm")  # fmt: skip
    pdf = ", report.pdf" if (args.folder / "report.pdf").exists() else ""
    print(f"wrote {args.folder}/metrics.json, error_map.ply, distances.csv, report.html{pdf}")
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from facerecon.progress import TerminalProgress
    from facerecon.validate import run_validate

    progress = TerminalProgress("validate")
    try:
        summary = run_validate(args.inputs, args.out, landmarks_dir=args.landmarks_dir, sex=args.sex,
                               build=args.build, workers=args.workers, scheduler=args.scheduler,
                               progress=progress)  # fmt: skip
    finally:
        progress.done()
    print(f"{summary['ok']} of {summary['cases']} cases ok ({summary['parallel']}, {summary['seconds']:.0f} s)")
    if "within_2_5mm_pct" in summary:
        w = summary["within_2_5mm_pct"]
        print(f"within 2.5 mm: mean {w['mean']:.1f} %, median {w['median']:.1f} % (min {w['min']:.1f}, "
              f"max {w['max']:.1f})")  # fmt: skip
    for f in summary["failed"]:
        print(f"failed: {f['case']}: {f['error']}")
    print(f"wrote {args.out}/cases.csv, summary.json")
    return 0 if summary["ok"] else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from facerecon.resources import resource_path

    sample = resource_path("samples", "vhf", "vhf_head_1mm.mha")
    print(f"sample: {sample} (Visible Human Female head CT, public domain; see CREDIT.md beside it)")
    print("step 1/3: extract skin and skull")
    keep: dict = {}
    rc = _cmd_extract(build_parser().parse_args(["extract", str(sample), "--out", str(args.out / "extract")]), keep)
    if rc:
        return rc
    print("step 2/3: place the skull landmarks automatically and reconstruct the face, Rhine & Moore F normal")
    print(f"  leaving out {DEMO_EXCLUDE}: this cadaver has no upper teeth and no molars, so the tissue depths at "
          "these tooth-borne landmarks mean little here (docs/samples/README.md); the paper left out spm2 and sbm2 "
          "too")  # fmt: skip
    rc = _cmd_reconstruct(build_parser().parse_args([
        "reconstruct", str(sample), "--out", str(args.out / "reconstruct"), "--sex", "F", "--exclude", DEMO_EXCLUDE,
    ]), prepared=keep["prepared"])  # fmt: skip
    if rc:
        return rc
    print("step 3/3: compare with the true skin of the same CT")
    return _cmd_evaluate(build_parser().parse_args(["evaluate", str(args.out / "reconstruct")]),
                         prepared=keep["prepared"])  # fmt: skip


def _cmd_bench(args: argparse.Namespace) -> int:
    from facerecon.bench import run_bench

    run_bench(json_path=args.json, data_dir=args.data, repeat=args.repeat)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from facerecon.volume.errors import SurfaceError, VolumeError

    parser = build_parser()
    args = parser.parse_args(argv)
    from facerecon.fitting.hints import GuideError
    from facerecon.fitting.landmarks import LandmarkError
    from facerecon.fitting.reconstruct import ReconstructionError
    from facerecon.fitting.skull_atlas import AtlasError
    from facerecon.fitting.tables import TableError
    from facerecon.fitting.warp import WarpError

    handlers = {"extract": _cmd_extract, "landmarks": _cmd_landmarks, "reconstruct": _cmd_reconstruct,
                "evaluate": _cmd_evaluate,
                "validate": _cmd_validate, "demo": _cmd_demo, "bench": _cmd_bench}  # fmt: skip
    user_errors = (VolumeError, SurfaceError, CliError, LandmarkError, TableError, WarpError, ReconstructionError,
                   GuideError, AtlasError)  # fmt: skip
    try:
        return handlers[args.command](args)
    except user_errors as exc:
        print(f"facerecon: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = exc.filename or ""
        print(f"facerecon: error: {where}{': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facerecon: interrupted", file=sys.stderr)
        return 130
