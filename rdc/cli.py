"""Command-line interface: parses arguments and hands over to the library; user errors are one line."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from rdc.errors import UserError

log = logging.getLogger("rdc")


def _add_common(parser: argparse.ArgumentParser, top: bool = False) -> None:
    # Sub-commands must not reset what was given before the command name: SUPPRESS keeps it.
    parser.add_argument("-v", "--verbose", action="count", default=0 if top else argparse.SUPPRESS,
                        help="more output (-v info, -vv debug and native library logs)")
    parser.add_argument("--log", metavar="FILE", default=None if top else argparse.SUPPRESS,
                        help="write the full log, native libraries included, to FILE")


def _cmd_run(args) -> int:
    from rdc.config import load_config
    from rdc.log import native_output_to
    from rdc.pipeline import Pipeline

    pipeline = Pipeline(load_config(args.config))
    with native_output_to(args.log):
        ran = pipeline.run(only=args.only, start=args.start, until=args.until, force=args.force)
    print(f"ran {len(ran)} step(s): {', '.join(ran) or 'nothing to do'}")
    return 0


def _cmd_status(args) -> int:
    from rdc.config import load_config
    from rdc.pipeline import Pipeline

    pipeline = Pipeline(load_config(args.config))
    states = pipeline.states()
    if not states:
        print("no steps")
    width = max((len(s.step.name) for s in states), default=0)
    for s in states:
        reason = f"  ({s.reason})" if s.reason else ""
        print(f"{s.step.name:<{width}}  {s.state}{reason}")
    return 0


def _cmd_steps(args) -> int:
    from rdc.pipeline import default_steps

    steps = default_steps()
    width = max((len(s.name) for s in steps), default=0)
    for i, step in enumerate(steps, 1):
        print(f"{i:2d}. {step.name:<{width}}  {step.doc}")
    return 0


def _cmd_config(args) -> int:
    from rdc.config import defaults_yaml, load_config

    if args.defaults:
        sys.stdout.write(defaults_yaml())
        return 0
    if args.check:
        load_config(args.check)
        print(f"{args.check}: valid")
        return 0
    raise UserError("rdc config: give --defaults or --check FILE")


def _cmd_synth(args) -> int:
    from rdc.synth.generate import generate

    summary = generate(args.out, preset=args.preset, seed=args.seed, gps=not args.no_gps)
    print(summary)
    return 0


def _cmd_demo(args) -> int:
    from rdc.demo import run_demo

    result = run_demo(Path(args.out), seed=args.seed)
    print((Path(args.out) / "demo_report.md").read_text())
    print(f"reports: {Path(args.out) / 'demo_report.md'}, {Path(args.out) / 'report' / 'summary.md'}")
    return 0 if result else 1


def _named_paths(specs, option: str) -> dict:
    out = {}
    for spec in specs or []:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise UserError(f"{option} {spec!r}: expected NAME=PATH")
        out[name] = Path(path)
    return out


def _ranges(text: str | None) -> tuple:
    if not text:
        return ()
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"--ranges {text!r}: expected depths in metres separated by commas, "
                        "e.g. 0,10,20,40,80") from None


def _cmd_eval(args) -> int:
    from tqdm import tqdm

    from rdc.eval.report import CLI_COLUMNS, evaluate
    from rdc.log import console_stream

    predictions = _named_paths(args.pred, "--pred")
    references = _named_paths(args.reference, "--reference")
    poses = _named_paths(args.pred_poses, "--pred-poses")
    unknown = set(poses) - set(predictions) - set(references)
    if unknown:
        raise UserError(f"--pred-poses {sorted(unknown)[0]}: NAME must be one of the --pred names")
    bar = lambda frames: tqdm(frames, desc="eval", unit="frame", file=console_stream(), disable=None)  # noqa: E731
    summary = evaluate(Path(args.dataset), predictions, Path(args.out), args.list and Path(args.list),
                       args.fpv and Path(args.fpv), args.min_depth, args.max_depth, args.scale,
                       args.interpolation, bar, poses, protocol=args.protocol, align=args.align,
                       align_per=args.align_per, crop=args.crop, invalid=args.invalid, ranges=_ranges(args.ranges),
                       references=references, workers=args.workers)
    from rdc.eval.protocols import PROTOCOL_COLUMNS

    keys = CLI_COLUMNS.get(args.protocol, ("density", *PROTOCOL_COLUMNS[args.protocol]))
    width = max(len(n) for n in summary)
    print(f"protocol {args.protocol}")
    print(f"{'algorithm':<{width}}  " + "  ".join(f"{k:>11}" for k in keys))
    for name, values in summary.items():
        print(f"{name:<{width}}  " + "  ".join(f"{values[k]:11.4f}" for k in keys)
              + ("  (reference)" if name in references else ""))
    print(f"report: {Path(args.out) / 'summary.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rdc", description="Rigid Depth Constructor: depth and odometry ground truth for your scene.")
    _add_common(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run the pipeline steps that are stale or pending")
    _add_common(run)
    run.add_argument("--config", required=True, help="scene YAML file")
    group = run.add_mutually_exclusive_group()
    group.add_argument("--only", metavar="STEP", help="run this step alone (even when done)")
    group.add_argument("--from", dest="start", metavar="STEP", help="start at this step")
    run.add_argument("--until", metavar="STEP", help="stop after this step")
    run.add_argument("--force", action="store_true", help="rerun the selected steps even when done")
    run.set_defaults(func=_cmd_run)

    status = sub.add_parser("status", help="show every step as done, stale (why) or pending")
    _add_common(status)
    status.add_argument("--config", required=True, help="scene YAML file")
    status.set_defaults(func=_cmd_status)

    steps = sub.add_parser("steps", help="list the pipeline steps in order")
    _add_common(steps)
    steps.set_defaults(func=_cmd_steps)

    config = sub.add_parser("config", help="print the default config, or check a config file")
    _add_common(config)
    config.add_argument("--defaults", action="store_true", help="print the full commented default YAML")
    config.add_argument("--check", metavar="FILE", help="validate FILE and report the first error")
    config.set_defaults(func=_cmd_config)

    ev = sub.add_parser("eval", help="score predicted depth maps against a dataset's ground truth")
    _add_common(ev)
    ev.add_argument("--dataset", required=True, help="folder of <sequence>/<frame>.npy ground truth")
    ev.add_argument("--pred", action="append", required=True, metavar="NAME=PATH",
                    help="predictions: a folder mirroring the dataset (.npy or 16-bit .png) or an .npz")
    ev.add_argument("--reference", action="append", metavar="NAME=PATH",
                    help="a reference predictor (same formats), reported apart and not ranked")
    ev.add_argument("--list", help="frames to evaluate (test_files.txt)")
    ev.add_argument("--fpv", help="flight-path vector per frame (fpv.txt: frame x y)")
    ev.add_argument("--protocol", choices=("rdc", "kitti", "monodepth2", "eigen"), default="rdc",
                    help="defaults of depth range, crop, alignment, missing predictions and metric table "
                         "(docs/metrics.md); every option below overrides them")
    ev.add_argument("--min-depth", type=float, default=None,
                    help="GT counts where min < gt < max (m); default: the protocol's")
    ev.add_argument("--max-depth", type=float, default=None, help="see --min-depth")
    ev.add_argument("--crop", choices=("none", "garg", "eigen"), default=None,
                    help="garg: rows 0.408-0.992 h, columns 0.036-0.964 w (monodepth2's Eigen split); "
                         "eigen: rows 0.332-0.914 h (Eigen et al., BTS)")
    ev.add_argument("--align", choices=("none", "median", "scale", "scale-shift"), default=None,
                    help="median: median(gt) / median(pred); scale: least squares in depth; scale-shift: "
                         "least squares in disparity")
    ev.add_argument("--align-per", choices=("image", "sequence"), default="image",
                    help="fit the alignment on each image or on each sequence")
    ev.add_argument("--invalid", choices=("fail", "exclude", "interpolate"), default=None,
                    help="predictions NaN, inf or <= 0 on GT pixels: fail (misses in every threshold "
                         "metric), exclude (left out), interpolate (filled as the KITTI devkit does)")
    ev.add_argument("--ranges", metavar="D0,D1,...", help="GT depth range edges (m) for a per-range breakdown")
    ev.add_argument("--scale", choices=("none", "median", "odometry"), default="none",
                    help="odometry: per frame, true over predicted displacement to the next frame (the "
                         "predictor's <sequence>/poses.txt); median: the same as --align median")
    ev.add_argument("--pred-poses", action="append", metavar="NAME=FOLDER",
                    help="where prediction NAME's <sequence>/poses.txt are (default: in its folder)")
    ev.add_argument("--interpolation", choices=("nearest", "linear"), default="nearest",
                    help="resizing of predictions of another resolution (same aspect ratio)")
    ev.add_argument("--workers", type=int, default=0, help="processes (0: one per CPU, at most 8)")
    ev.add_argument("--out", default="report", help="report folder")
    ev.set_defaults(func=_cmd_eval)

    demo = sub.add_parser("demo", help="synthetic scene -> every step -> evaluation, checked against the truth")
    _add_common(demo)
    demo.add_argument("--out", default="rdc-demo", help="folder for the scene, its workspace and reports")
    demo.add_argument("--seed", type=int, default=3, help="seed of the synthetic scene")
    demo.set_defaults(func=_cmd_demo)

    synth = sub.add_parser("synth", help="generate a synthetic scene with exact ground truth")
    _add_common(synth)
    synth.add_argument("--out", required=True, help="folder to write the scene into")
    synth.add_argument("--preset", choices=("small", "medium", "indoor"), default="small",
                       help="small/medium: an outdoor site with drone videos and GPS; indoor: a furnished room, "
                            "handheld rolled cameras, weak-texture walls, a wrong EXIF focal, no GPS")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--no-gps", action="store_true",
                       help="no position in the metadata nor the photos, the scan in a random similarity")
    synth.set_defaults(func=_cmd_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rdc.log import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, args.log)
    try:
        return args.func(args)
    except UserError as exc:
        print(f"rdc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rdc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
