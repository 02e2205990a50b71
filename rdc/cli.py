"""Command-line interface: parses arguments and hands over to the library; user errors are one line."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from rdc.errors import UserError, os_error_line

log = logging.getLogger("rdc")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows each option's default (unless none, false or already said) and keeps epilogs as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "(default" in text or action.default in (None, False, argparse.SUPPRESS) \
                or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class _TopParser(argparse.ArgumentParser):
    """`rdc stauts`: one line naming the closest command; any other error of the command line: one line."""

    def _check_value(self, action, value):
        if isinstance(action, argparse._SubParsersAction) and value not in action.choices:
            import difflib

            close = difflib.get_close_matches(value, list(action.choices), n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise argparse.ArgumentError(None, f"unknown command {value!r}; {hint}`rdc --help` lists them")
        super()._check_value(action, value)

    def error(self, message: str):
        hint = "" if "--help" in message else " (`rdc --help` shows the usage)"
        self.exit(2, f"{self.prog}: error: {message}{hint}\n")


class _Parser(argparse.ArgumentParser):
    """An epilog may be a function (the step list imports every step: only when help is shown)."""

    def format_help(self) -> str:
        if callable(self.epilog):
            self.epilog = self.epilog()
        return super().format_help()


def _add_common(parser: argparse.ArgumentParser, top: bool = False) -> None:
    # Sub-commands must not reset what was given before the command name: SUPPRESS keeps it.
    parser.add_argument("-v", "--verbose", action="count", default=0 if top else argparse.SUPPRESS,
                        help="more output: -v details (per-step figures, choices made), "
                             "-vv also the native libraries' logs (COLMAP, open3d) on the terminal")
    parser.add_argument("--log", metavar="FILE", default=None if top else argparse.SUPPRESS,
                        help="the full log, native libraries included (default: logs/rdc.log in the "
                             "workspace, or in the --out folder)")


def _log_file(args) -> Path | None:
    """--log, else the default log of the folder the command works in (None: a command that keeps none)."""
    from rdc.log import default_log_path

    if args.log:
        return Path(args.log)
    if args.command in ("run", "check"):
        return default_log_path(args.loaded_config["workspace"])
    if args.command in ("demo", "synth", "eval"):
        return default_log_path(args.out)
    return None


def _prepare_run(args) -> None:
    """What can stop a run before it starts, said before anything is imported, checked or written:
    the step names, the options that do not go together, the config and its paths."""
    from rdc.config import load_config
    from rdc.steps.catalog import check_step_name
    from rdc.validate import check_config

    for name, option in ((args.only, "--only"), (args.start, "--from"), (args.until, "--until")):
        check_step_name(name, option)
    if args.only and args.until:
        raise UserError(f"--only {args.only} runs that step alone: --until {args.until} cannot go with it "
                        "(--from STEP --until STEP runs a range)")
    config = load_config(args.config)
    if args.executor:
        from rdc.executor import executor_option

        config["executor"] = {**config["executor"], **executor_option(args.executor)}
    check_config(config)
    args.loaded_config = config


def _cmd_run(args) -> int:
    from rdc.pipeline import Pipeline
    from rdc.preflight import preflight

    config = args.loaded_config
    pipeline = Pipeline(config)
    if args.no_check:
        estimate = {}
    else:  # only the disk of the steps this run will run must fit
        steps = pipeline.to_run(only=args.only, start=args.start, until=args.until, force=args.force)
        estimate = preflight(config, quiet=True, steps=steps).estimate
    if config["executor"]["kind"] == "dask":
        pipeline.executor  # a scheduler that does not answer is an error now, not after the first steps
    try:
        pipeline.run(only=args.only, start=args.start, until=args.until, force=args.force,
                     estimate=estimate.get("steps_s"))
    finally:
        pipeline.close()  # a stopped run too: the page shows what ran, and a rejected registration's report
        page = _write_report(Path(config["workspace"]))
    _print_run_summary(pipeline, page, estimate)
    return 0


def _print_run_summary(pipeline, page: Path | None, estimate: dict) -> None:
    from rdc.log import log_file_path, text_table
    from rdc.preflight import against_estimate

    ran = [name for name, outcome, _ in pipeline.outcomes if outcome == "ran"]
    print(f"ran {len(ran)} step(s): {', '.join(ran) or 'nothing to do'}")
    rows = [("step", "result", "time")] + [(name, outcome, wall) for name, outcome, wall in pipeline.outcomes]
    print(text_table(rows))
    if estimate and pipeline.measured:  # what the run took beside what rdc check said it would
        table = text_table(against_estimate(pipeline.measured, estimate))
        print(f"against rdc check's estimates (on {estimate['cores']} cores):\n{table}")
        log.debug(f"the steps that ran against rdc check's estimates:\n{table}")  # the log file's copy
    print(text_table([("report", str(page) if page else "not written (see the log)"),
                      ("log", str(log_file_path() or "none"))]))


def _write_report(workspace: Path, eval_dirs: list[Path] | None = None) -> Path | None:
    from rdc.report_html import write_report

    if not workspace.is_dir():
        return None
    try:
        return write_report(workspace, eval_dirs)
    except Exception as exc:  # the page is a convenience: never the reason a run fails
        log.warning(f"report.html not written: {type(exc).__name__}: {exc}")
        return None


def _prepare_check(args) -> None:
    """A config that does not load, or an input folder that is not there: one line, nothing written."""
    from rdc.config import load_config

    config = load_config(args.config)
    if not Path(config["input"]).is_dir():
        raise UserError(f"input: {config['input']} not found (the folder `input:` of {args.config} names); "
                        "nothing to check")
    args.loaded_config = config


def _cmd_check(args) -> int:
    from rdc.preflight import preflight

    report = preflight(args.loaded_config)
    print(report.text())
    return 0 if report.ok else 2


def _cmd_metadata(args) -> int:
    from rdc.io.telemetry import convert

    target, table = convert(args.source, Path(args.telemetry), args.video and Path(args.video),
                            args.out and Path(args.out), args.frames, args.fps, args.start, args.offset,
                            args.altitude_offset, altitude=args.altitude, columns=args.columns,
                            time_unit=args.time_unit, absolute=args.absolute)
    print(f"{target}: {len(table)} frames, {int(table.location_valid.sum())} with a position")
    return 0


def _cmd_report(args) -> int:
    from rdc.config import load_config
    from rdc.report_html import write_report

    print(write_report(Path(load_config(args.config)["workspace"])))
    return 0


def _cmd_status(args) -> int:
    from rdc.config import load_config
    from rdc.pipeline import Pipeline
    from rdc.steps.catalog import light_steps

    pipeline = Pipeline(load_config(args.config), light_steps())
    states = pipeline.states()
    if not states:
        print("no steps")
    width = max((len(s.step.name) for s in states), default=0)
    for s in states:
        reason = f"  ({s.reason})" if s.reason else ""
        print(f"{s.step.name:<{width}}  {s.state}{reason}")
    return 0


def _cmd_steps(args) -> int:
    from rdc.steps.catalog import light_steps

    steps = light_steps()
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
        from rdc.validate import check_config

        check_config(load_config(args.check))
        print(f"{args.check}: valid (paths, layout, CRS and the clouds' own CRS checked)")
        return 0
    raise UserError("rdc config: give --defaults or --check FILE")


def _cmd_synth(args) -> int:
    from rdc.synth.generate import generate

    summary = generate(args.out, preset=args.preset, seed=args.seed, gps=not args.no_gps)
    print(summary)
    return 0


def _cmd_demo(args) -> int:
    from rdc.demo import run_demo

    from rdc.log import log_file_path, markdown_as_text, text_table

    out = Path(args.out)
    result = run_demo(out, seed=args.seed)
    page = _write_report(out / "workspace", [out / "report"])
    print(text_table([("step", "result", "time"), *result["steps"]]) + "\n")
    print(markdown_as_text((out / "demo_report.md").read_text()))
    print(text_table([("report", str(page) if page else "not written (see the log)"),
                      ("against the truth", str(out / "demo_report.md")),
                      ("evaluation", str(out / "report" / "summary.md")), ("log", str(log_file_path() or "none"))]))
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


def _eval_executor(value: str | None):
    """A Dask executor for --executor dask or an address; None (the eval's own processes) otherwise."""
    from rdc.executor import executor_option, make_executor

    option = executor_option(value) if value else {"kind": "local"}
    return make_executor(option) if option["kind"] == "dask" else None


def _cmd_eval_flow(args) -> int:
    """rdc eval --flow: EPE and Fl-all of predicted optical flow (rdc.eval.flow)."""
    from rdc.eval.flow import COLUMNS, evaluate_flow

    if args.flow < 1:
        raise UserError(f"--flow {args.flow}: the stride is a number of frames, 1 or more")
    predictions = _named_paths(args.pred, "--pred")
    summary = evaluate_flow(Path(args.dataset), predictions, Path(args.out), args.flow, args.list and Path(args.list))
    width = max(len(n) for n in summary)
    print(f"optical flow, frame t to t+{args.flow}")
    print(f"{'algorithm':<{width}}  " + "  ".join(f"{k:>11}" for k in COLUMNS))
    for name, values in summary.items():
        print(f"{name:<{width}}  " + "  ".join(f"{values[k]:11.4f}" for k in COLUMNS))
    print(f"report: {Path(args.out) / 'flow_summary.md'}")
    return 0


def _single_threaded_blas() -> None:
    """rdc eval's work is its own kernels, one process per core: the BLAS libraries of numpy and
    scipy (imported by numba) would only start a thread pool each, a quarter of the command's fixed
    CPU cost on a small job. Set before numpy is imported; a user's own setting is kept."""
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _cmd_eval(args) -> int:
    _single_threaded_blas()
    if args.flow is not None:
        return _cmd_eval_flow(args)
    from rdc.eval.report import CLI_COLUMNS, evaluate
    from rdc.progress import progress

    predictions = _named_paths(args.pred, "--pred")
    references = _named_paths(args.reference, "--reference")
    poses = _named_paths(args.pred_poses, "--pred-poses")
    unknown = set(poses) - set(predictions) - set(references)
    if unknown:
        raise UserError(f"--pred-poses {sorted(unknown)[0]}: NAME must be one of the --pred names")
    bar = lambda frames: progress(frames, "eval", unit="frame", logger="rdc.eval")  # noqa: E731
    executor = _eval_executor(args.executor)
    try:
        summary = evaluate(Path(args.dataset), predictions, Path(args.out), args.list and Path(args.list),
                           args.fpv and Path(args.fpv), args.min_depth, args.max_depth, args.scale,
                           args.interpolation, bar, poses, protocol=args.protocol, align=args.align,
                           align_per=args.align_per, crop=args.crop, invalid=args.invalid, ranges=_ranges(args.ranges),
                           references=references, workers=args.workers, gt_pixels=args.gt_pixels, executor=executor,
                           draw_plots=not args.no_plots)
    finally:
        if executor is not None:
            executor.close()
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


TOP_EXAMPLES = """examples:
  rdc demo --out /tmp/demo                    # everything on a synthetic scene, checked against its truth
  rdc synth --out /tmp/scene                  # a synthetic scene with exact truth
  rdc check --config /tmp/scene/scene.yaml    # what is there, and the disk, memory and time to expect
  rdc run --config /tmp/scene/scene.yaml      # every step that is stale or pending
  rdc status --config /tmp/scene/scene.yaml

every command: rdc COMMAND --help"""

METADATA_EXAMPLES = """examples:
  rdc metadata --from dji-srt Videos/DJI_0001.SRT --video Videos/DJI_0001.MP4
  rdc metadata --from gpx track.gpx --video Videos/walk.mp4 --start 2024-05-01T10:02:03Z
  rdc metadata --from csv flight.csv --video Videos/clip.mp4 --time-unit ms \\
      --columns time=time_ms,latitude=lat,longitude=lon,altitude=alt"""


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("rdc")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def _run_epilog() -> str:
    from rdc.steps.catalog import light_steps

    steps = light_steps()
    width = max(len(s.name) for s in steps)
    lines = [f"  {i:2d}. {s.name:<{width}}  {s.doc}" for i, s in enumerate(steps, 1)]
    return ("steps, in order (STEP for --only, --from, --until):\n" + "\n".join(lines) +
            "\n\nexamples:\n  rdc run --config scene.yaml\n  rdc run --config scene.yaml --until register_lidar"
            "\n  rdc run --config scene.yaml --only export --force")


def build_parser() -> argparse.ArgumentParser:
    parser = _TopParser(
        prog="rdc", description="Rigid Depth Constructor: depth and odometry ground truth for your scene.",
        formatter_class=_HelpFormatter, epilog=TOP_EXAMPLES)
    _add_common(parser, top=True)
    parser.add_argument("--version", action="version", version=f"rdc {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=lambda **kw: _Parser(formatter_class=_HelpFormatter, **kw))

    run = sub.add_parser("run", help="run the pipeline steps that are stale or pending", epilog=_run_epilog)
    _add_common(run)
    run.add_argument("--config", required=True, help="scene YAML file")
    run.add_argument("--no-check", action="store_true", help="skip the pre-flight check (rdc check)")
    group = run.add_mutually_exclusive_group()
    group.add_argument("--only", metavar="STEP", help="run this step alone (even when done)")
    group.add_argument("--from", dest="start", metavar="STEP", help="start at this step")
    run.add_argument("--until", metavar="STEP", help="stop after this step")
    run.add_argument("--force", action="store_true", help="rerun the selected steps even when done")
    run.add_argument("--executor", metavar="WHERE", help="where per-unit work runs: local, dask (a LocalCluster "
                     "on this machine) or a Dask scheduler's address tcp://host:8786 (overrides the config's "
                     "executor section; docs/guide.md, 'Running on a cluster')")
    run.set_defaults(func=_cmd_run, prepare=_prepare_run)

    check = sub.add_parser("check", help="pre-flight: inputs, clouds, GPS, and the disk, memory and time to expect",
                           epilog="example:\n  rdc check --config scene.yaml")
    _add_common(check)
    check.add_argument("--config", required=True, help="scene YAML file")
    check.set_defaults(func=_cmd_check, prepare=_prepare_check)

    metadata = sub.add_parser("metadata", help="build a video's <stem>_metadata.csv from drone or phone telemetry",
                              epilog=METADATA_EXAMPLES)
    _add_common(metadata)
    metadata.add_argument("telemetry", help="the telemetry file (.SRT, .gpx, .csv)")
    metadata.add_argument("--from", dest="source", required=True, choices=("dji-srt", "gpx", "csv"),
                          help="its format")
    metadata.add_argument("--video", help="the video (its frames are counted, its fps and creation time read)")
    metadata.add_argument("--frames", type=int, help="frame count, instead of --video")
    metadata.add_argument("--fps", type=float, help="frame rate, instead of --video")
    metadata.add_argument("--out", help="CSV to write (default: <video stem>_metadata.csv beside the video)")
    metadata.add_argument("--start", help="the video's first frame in UTC (ISO 8601), for absolute times "
                                          "(gpx, csv --time-unit iso); default: the video's creation time")
    metadata.add_argument("--offset", type=float, default=0.0,
                          help="seconds added to every frame's time before looking it up in the telemetry")
    metadata.add_argument("--altitude-offset", type=float, default=0.0,
                          help="metres added to every altitude (to the scan's vertical datum: docs/guide.md)")
    metadata.add_argument("--altitude", choices=("abs", "rel"), default="abs",
                          help="dji-srt: abs_alt, or rel_alt (height above take-off)")
    metadata.add_argument("--columns", default="", help="csv: OURS=THEIRS for time, latitude, longitude, altitude "
                          "and the gimbal's yaw, pitch, roll (degrees)")
    metadata.add_argument("--time-unit", choices=("s", "ms", "us", "iso"), default="s", help="csv: the time column's unit")
    metadata.add_argument("--absolute", action="store_true",
                          help="csv: numeric times are since the Unix epoch, not since the video's start")
    metadata.set_defaults(func=_cmd_metadata)

    report = sub.add_parser("report", help="write the workspace's report.html again (rdc run writes it)")
    _add_common(report)
    report.add_argument("--config", required=True, help="scene YAML file")
    report.set_defaults(func=_cmd_report)

    status = sub.add_parser("status", help="show every step as done, running, stale (why) or pending")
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
    ev.add_argument("--gt-pixels", choices=("all", "measured"), default="all",
                    help="a dense dataset (render_depth.density: dense): score on every GT pixel, or only "
                         "on the scan points' own (<sequence>/measured/<frame>.png)")
    ev.add_argument("--flow", type=int, nargs="?", const=1, default=None, metavar="STRIDE",
                    help="score predicted optical flow instead of depth: <sequence>/<frame>.png (KITTI flow), "
                         ".npy (H x W x 2) or .flo against the dataset's <sequence>/flow/ (STRIDE k > 1: "
                         "flow_<k>/); EPE and Fl-all (docs/metrics.md)")
    ev.add_argument("--workers", type=int, default=0, help="processes (0: one per idle CPU, at most 8 and one "
                    "per 1,000 frames; a small job or a busy machine is scored in this process)")
    ev.add_argument("--executor", metavar="WHERE", help="score on a Dask cluster: dask (a LocalCluster here) or a "
                    "scheduler's address tcp://host:8786; the dataset and predictions on a file system the workers see")
    ev.add_argument("--no-plots", action="store_true", help="summary.json and summary.md only, no SVG plots nor "
                    "their CSVs (for scripts that read the figures)")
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
    synth.add_argument("--preset", choices=("small", "medium", "indoor", "large"), default="small",
                       help="small/medium: an outdoor site with drone videos and GPS; indoor: a furnished room, "
                            "handheld rolled cameras, weak-texture walls, a wrong EXIF focal, no GPS; large: a "
                            "300 x 120 m site, a 20M-point scan and 5,000 video frames, for benchmarks (1.4 GB, "
                            "about 30 min)")
    synth.add_argument("--seed", type=int, default=0, help="seed of the scene")
    synth.add_argument("--no-gps", action="store_true",
                       help="no position in the metadata nor the photos, the scan in a random similarity")
    synth.set_defaults(func=_cmd_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    import contextlib

    from rdc.log import native_output_to, setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, None)
    try:
        if getattr(args, "prepare", None):
            args.prepare(args)  # a run that cannot start stops here: no log file, no workspace
        log_file = _log_file(args)
        setup_logging(args.verbose, log_file)
        # Native libraries print to fd 1 and 2: into the log (or nowhere), on the terminal with -vv only.
        with contextlib.nullcontext() if args.verbose >= 2 else native_output_to(log_file):
            return args.func(args)
    except UserError as exc:
        print(f"rdc: error: {' '.join(str(exc).splitlines())}", file=sys.stderr)  # one line, whatever the message
        return 2
    except KeyboardInterrupt:
        print("rdc: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # a full disk, a read-only folder: the user's to fix, the trace in the log
        print(f"rdc: error: {os_error_line(exc)}{_trace_note(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: one line here, the full trace in the log
        print(f"rdc: error: unexpected {type(exc).__name__}: {_first_line(exc)}{_trace_note(exc)}; "
              "this is a bug in rdc, please report it with that log", file=sys.stderr)
        return 1


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else "(no message)"


def _trace_note(exc: BaseException) -> str:
    from rdc.log import write_crash_log

    path = write_crash_log(exc)
    return f" (full trace in {path})" if path else ""


if __name__ == "__main__":
    sys.exit(main())
