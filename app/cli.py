"""The `facerecon` command line. Every sub-command calls the same core code as the workstation."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from facerecon import __version__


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

    de = sub.add_parser("demo", help="the main job on the bundled sample CT (Visible Human Female head)")
    de.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")

    be = sub.add_parser("bench", help="time the pipeline on the real VHF series and compare with references")
    be.add_argument("--json", type=Path, help="write the figures to this JSON file")
    be.add_argument("--data", type=Path, help="the shared data folder (default: ../shared/data)")
    be.add_argument("--repeat", type=_positive_int, default=3, help="runs per timing; the median is reported")
    return parser


def _cmd_extract(args: argparse.Namespace) -> int:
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
        record = run_extract(args.input, args.out, options, progress=progress)
    finally:
        progress.done()
    th = record["thresholds"]
    print(f"skin  {record['skin']['triangles']:>8,} triangles at {th['skin_hu']:.0f} HU ({th['skin_method']})")
    print(f"skull {record['skull']['triangles']:>8,} triangles at {th['bone_hu']:.0f} HU ({th['bone_method']})")
    for warning in record["volume"]["meta"].get("warnings", []):
        print(f"warning: {warning}")
    print(f"wrote {args.out}/skin.ply, skull.ply, extract.json" + ("" if args.no_preview else ", preview.png"))
    print(f"total {record['timings_s']['total']:.1f} s")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from facerecon.resources import resource_path

    sample = resource_path("samples", "vhf", "vhf_head_1mm.mha")
    print(f"sample: {sample} (Visible Human Female head CT, public domain; see CREDIT.md beside it)")
    ns = build_parser().parse_args(["extract", str(sample), "--out", str(args.out)])
    return _cmd_extract(ns)


def _cmd_bench(args: argparse.Namespace) -> int:
    from facerecon.bench import run_bench

    run_bench(json_path=args.json, data_dir=args.data, repeat=args.repeat)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from facerecon.volume.errors import SurfaceError, VolumeError

    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"extract": _cmd_extract, "demo": _cmd_demo, "bench": _cmd_bench}
    try:
        return handlers[args.command](args)
    except (VolumeError, SurfaceError, CliError) as exc:
        print(f"facerecon: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = exc.filename or ""
        print(f"facerecon: error: {where}{': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facerecon: interrupted", file=sys.stderr)
        return 130
