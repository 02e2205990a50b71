"""Evaluation throughput before and after, in one run: image pixels per second and per CPU second on a
synthetic set of frames (default 1000 at 1242x375, 30 % of the pixels with GT), and peak memory.

    python benchmarks/eval.py [--frames 1000] [--distinct 50] [--workers 2] [--skip-baseline]
    python benchmarks/eval.py --fixed-cost 20,200 [--repeat 2]

"before" is the accumulator rdc eval had until issue 16 (copied below, `BaselineAccumulator`), fed
frame by frame in one process as its evaluate() did, without writing its report; "after" is today's
`evaluate()` end to end, report and plots included, in one process and with --workers processes.
Each runs in a fresh process of its own, so that its peak RSS is its own. CPU seconds: the process's
own and, for the workers (forked from a fork server, not children of the process), the CPU time each
spends on its tasks (their start-up and the fork server's one import are not counted). Peak RSS of
a parallel run: main process + each worker + the fork server (an upper bound: shared pages count once
per process). With --distinct below
--frames, that many distinct frames are written and listed again and again (test_files.txt) up to
--frames: the streaming evaluation does the same work and keeps the same state per frame, without
10k frames on disk (10000 frames: the < 2 GB RSS check; --skip-baseline to spare the slow path).

--fixed-cost SMALL,LARGE times the `rdc eval` command itself (a fresh process each time: imports,
numba's cached kernels, workers, report and plots) at SMALL and LARGE frames, by default and with
--workers 1, and extrapolates its cost at 0 frames and per frame (issue 27: under 1.5 CPU s fixed).
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SHAPE = (375, 1242)


# ---- the accumulator before issue 16, unchanged but for the names ------------------------------------

DELTAS = (1.25, 1.25 ** 2, 1.25 ** 3)
LOG_RATIO_RANGE = (-2.0, 2.0)
LOG_RATIO_BINS = 2000
REL_ERROR_MAX = 2.0
REL_ERROR_BINS = 400


def baseline_valid_pairs(gt_m, est_m, min_depth, max_depth):
    gt_ok = np.isfinite(gt_m) & (gt_m >= min_depth) & (gt_m <= max_depth)
    est_ok = np.isfinite(est_m) & (est_m > 0)
    mask = gt_ok & est_ok
    return mask, gt_m[mask].astype(np.float64), np.clip(est_m[mask].astype(np.float64), min_depth, max_depth), \
        int((gt_ok & ~est_ok).sum())


def baseline_per_image_metrics(gt, est):
    ratio = np.maximum(gt / est, est / gt)
    log_diff = np.log(est) - np.log(gt)
    return {"abs_rel": float(np.mean(np.abs(gt - est) / gt)), "sq_rel": float(np.mean((gt - est) ** 2 / gt)),
            "rmse": float(np.sqrt(np.mean((gt - est) ** 2))),
            "rmse_log": float(np.sqrt(np.mean(log_diff ** 2))),
            "silog": float(np.sqrt(max(np.mean(log_diff ** 2) - np.mean(log_diff) ** 2, 0.0)) * 100),
            "log10": float(np.mean(np.abs(np.log10(gt) - np.log10(est)))),
            "a1": float(np.mean(ratio < 1.25)), "a2": float(np.mean(ratio < 1.25 ** 2)),
            "a3": float(np.mean(ratio < 1.25 ** 3))}


@dataclass
class BaselineAccumulator:
    min_depth: float = 1e-2
    max_depth: float = 250.0
    depth_bins: int = 50
    fpv_bins: int = 40
    fpv_max_px: float = 800.0
    sums: dict = field(default_factory=lambda: dict.fromkeys(
        ("n", "abs", "rel", "log_abs", "sq", "log_sq", "p1", "p2", "p3"), 0.0))
    per_image: list = field(default_factory=list)
    invalid_estimates: int = 0
    frames: int = 0

    def __post_init__(self):
        self.log_ratio_hist = np.zeros(LOG_RATIO_BINS, np.int64)
        self.depth_edges = np.geomspace(self.min_depth, self.max_depth, self.depth_bins + 1)
        self.rel_by_gt = np.zeros((self.depth_bins, REL_ERROR_BINS), np.int64)
        self.rel_by_est = np.zeros((self.depth_bins, REL_ERROR_BINS), np.int64)
        self.error_map_sum = None
        self.error_map_count = None

    def add(self, gt_m, est_m):
        mask, gt, est, invalid = baseline_valid_pairs(gt_m, est_m, self.min_depth, self.max_depth)
        self.invalid_estimates += invalid
        self.frames += 1
        if not len(gt):
            return
        diff, log_diff = est - gt, np.log(est) - np.log(gt)
        rel = np.abs(diff) / gt
        s = self.sums
        s["n"] += len(gt)
        s["abs"] += np.abs(diff).sum()
        s["rel"] += rel.sum()
        s["log_abs"] += np.abs(log_diff).sum()
        s["sq"] += (diff ** 2).sum()
        s["log_sq"] += (log_diff ** 2).sum()
        for key, delta in zip(("p1", "p2", "p3"), DELTAS):
            s[key] += (np.abs(log_diff) <= np.log(delta)).sum()
        self.per_image.append(baseline_per_image_metrics(gt, est))
        hist, _ = np.histogram(np.clip(log_diff, *LOG_RATIO_RANGE), LOG_RATIO_BINS, LOG_RATIO_RANGE)
        self.log_ratio_hist += hist
        rel_bin = np.minimum((rel / REL_ERROR_MAX * REL_ERROR_BINS).astype(int), REL_ERROR_BINS - 1)
        for table, depth in ((self.rel_by_gt, gt), (self.rel_by_est, est)):
            depth_bin = np.clip(np.searchsorted(self.depth_edges, depth) - 1, 0, self.depth_bins - 1)
            np.add.at(table, (depth_bin, rel_bin), 1)
        if self.error_map_sum is None:
            self.error_map_sum, self.error_map_count = np.zeros(gt_m.shape), np.zeros(gt_m.shape, np.int64)
        if self.error_map_sum.shape == gt_m.shape:
            self.error_map_sum[mask] += rel
            self.error_map_count[mask] += 1

    def mre(self) -> float:
        return self.sums["rel"] / max(self.sums["n"], 1)


# ---- the runs ---------------------------------------------------------------------------------------

def write_frames(root: Path, frames: int, distinct: int) -> Path:
    rng = np.random.default_rng(0)
    for folder in ("gt/seq", "pred/seq"):
        (root / folder).mkdir(parents=True)
    for i in range(distinct):
        gt = rng.uniform(1, 80, SHAPE).astype(np.float32)
        gt[rng.uniform(size=gt.shape) < 0.7] = np.inf  # lidar-like sparsity
        np.save(root / "gt" / "seq" / f"{i:06d}.npy", gt)
        np.save(root / "pred" / "seq" / f"{i:06d}.npy", np.where(np.isfinite(gt), gt, 20) * 1.05)
    listed = root / "test_files.txt"
    listed.write_text("".join(f"seq/{i % distinct:06d}.jpg\n" for i in range(frames)))
    return listed


def _usage():
    self, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.perf_counter(), self.ru_utime + self.ru_stime, children.ru_utime + children.ru_stime


def run_baseline(root: Path) -> dict:
    frames = [line.split()[0].removesuffix(".jpg") for line in (root / "test_files.txt").read_text().splitlines()]
    start = _usage()
    acc = BaselineAccumulator()
    for frame in frames:
        gt = np.load(root / "gt" / f"{frame}.npy")
        acc.add(gt, np.load(root / "pred" / f"{frame}.npy").astype(np.float32))
    return _measure(start, acc.mre())


def run_new(root: Path, workers: int) -> dict:
    import json

    from rdc.eval.report import evaluate

    start = _usage()
    out = root / f"report{workers}"
    summary = evaluate(root / "gt", {"pred": root / "pred"}, out, root / "test_files.txt", workers=workers)
    # workers come from a fork server, not from this process: their CPU time and peak RSS are what they
    # report; the fork server's own peak RSS is read from /proc (CPU: its one import, not counted)
    run = json.loads((out / "summary.json").read_text())["run"]
    return _measure(start, summary["pred"]["MRE"], run.get("worker_cpu_s", 0.0), run.get("worker_peak_rss_mb", 0.0),
                    _fork_server_rss_mb())


def _fork_server_rss_mb() -> float:
    from multiprocessing import forkserver

    pid = getattr(forkserver._forkserver, "_forkserver_pid", None)
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        return next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM")) / 1024
    except (OSError, StopIteration, ValueError):
        return 0.0


def _measure(start, mre: float, worker_cpu_s: float = 0.0, worker_rss_mb: float = 0.0, server_rss_mb: float = 0.0):
    end = _usage()
    return {"wall_s": end[0] - start[0], "cpu_s": (end[1] - start[1]) + (end[2] - start[2]) + worker_cpu_s,
            "mre": mre, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "worker_rss_mb": worker_rss_mb, "server_rss_mb": server_rss_mb}


def _child(connection, func, args) -> None:
    connection.send(func(*args))
    connection.close()


def in_fresh_process(func, *args) -> dict:
    """func(*args) in a spawned process of its own (not a pool's daemon: it may start workers)."""
    context = multiprocessing.get_context("spawn")
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child, args=(sender, func, args))
    process.start()
    result = receiver.recv()
    process.join()
    return result


def report(label: str, result: dict, pixels: int, workers: int) -> str:
    """One line; peak RSS: the sum of the main process's, every worker's and the fork server's peaks
    (an upper bound: pages they share count once per process)."""
    processes = 1 + (workers + 1 if workers > 1 else 0)
    rss = result["rss_mb"] + (workers * result["worker_rss_mb"] + result["server_rss_mb"] if workers > 1 else 0)
    return (f"{label:<26} {result['wall_s']:7.2f} s wall {pixels / result['wall_s'] / 1e6:7.2f} M px/s   "
            f"{result['cpu_s']:7.2f} CPU s {pixels / result['cpu_s'] / 1e6:7.2f} M px/CPU s   "
            f"peak RSS {rss:6.0f} MB ({processes} process{'es' if processes > 1 else ''})   MRE {result['mre']:.6f}")


def run_cli(root: Path, frames: int, workers: int | None, *extra: str) -> tuple[float, float]:
    """(wall s, CPU s) of `rdc eval` on the first `frames` listed frames, as a user runs it: a fresh
    process, imports, numba's cache, workers and the report with its plots included (the CPU time of
    the processes it started too: each is waited for, so their time adds up in ours)."""
    import os
    import subprocess
    import sys

    listed = root / f"test_files_{frames}.txt"
    listed.write_text("".join((root / "test_files.txt").read_text().splitlines(keepends=True)[:frames]))
    argv = [sys.executable, "-m", "rdc.cli", "eval", "--dataset", str(root / "gt"), "--pred", f"pred={root / 'pred'}",
            "--list", str(listed), "--out", str(root / f"cli_report_{frames}_{workers}")]
    if workers is not None:
        argv += ["--workers", str(workers)]
    argv += list(extra)
    _become_subreaper()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run(argv, capture_output=True, text=True, cwd=Path(__file__).parents[1],
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    wall = time.perf_counter() - start
    _reap_orphans()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode:
        raise SystemExit(f"rdc eval failed: {result.stderr[-800:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _become_subreaper() -> None:
    """The eval's fork server outlives it (its workers' parent): as the subreaper (Linux) this process
    inherits it and, once it is reaped, its CPU time and its workers' count in RUSAGE_CHILDREN."""
    import ctypes

    ctypes.CDLL(None).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER


def _reap_orphans(timeout_s: float = 30.0) -> None:
    import os

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            time.sleep(0.05)


def fixed_cost(root: Path, small: int, large: int, repeat: int) -> None:
    """`rdc eval` at `small` and `large` frames, by default and with --workers 1: the cost at 0 frames
    (extrapolated from the two) and per frame, CPU and wall; the best of `repeat` runs after a first one
    (which may compile numba's kernels into its cache)."""
    run_cli(root, small, 1)  # numba's cache, the file cache
    print(f"rdc eval, {small} and {large} frames, best of {repeat} (load {__import__('os').getloadavg()[0]:.1f}):")
    for workers, extra, label in ((None, (), "default"), (1, (), "--workers 1"), (None, ("--no-plots",), "--no-plots")):
        best = {n: min((run_cli(root, n, workers, *extra) for _ in range(repeat)), key=lambda r: r[1])
                for n in (small, large)}
        for index, unit in ((1, "CPU"), (0, "wall")):
            per_frame = (best[large][index] - best[small][index]) / (large - small)
            fixed = best[small][index] - small * per_frame
            print(f"  {label:<16} {unit:<4} {small} frames {best[small][index]:6.2f} s, {large} frames "
                  f"{best[large][index]:6.2f} s -> fixed {fixed:5.2f} s + {1000 * per_frame:5.1f} ms/frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--distinct", type=int, default=50, help="distinct frames on disk")
    parser.add_argument("--workers", type=int, default=2, help="processes of the parallel run")
    parser.add_argument("--skip-baseline", action="store_true", help="only today's evaluate()")
    parser.add_argument("--fixed-cost", metavar="SMALL,LARGE", help="instead: the `rdc eval` command at SMALL and "
                        "LARGE frames (20,200 say), by default and with --workers 1: its cost at 0 frames and per frame")
    parser.add_argument("--repeat", type=int, default=2, help="--fixed-cost: runs of each, the best kept")
    args = parser.parse_args()
    if args.fixed_cost:
        small, large = (int(v) for v in args.fixed_cost.split(","))
        with tempfile.TemporaryDirectory() as tmp:
            write_frames(Path(tmp), large, min(args.distinct, large))
            fixed_cost(Path(tmp), small, large, args.repeat)
        return
    distinct = min(args.distinct, args.frames)
    pixels = args.frames * SHAPE[0] * SHAPE[1]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_frames(root, args.frames, distinct)
        print(f"{args.frames} frames of {SHAPE[1]}x{SHAPE[0]} ({distinct} distinct), {pixels / 1e6:.0f} M image pixels")
        results = {}
        if not args.skip_baseline:
            results["before"] = in_fresh_process(run_baseline, root)
            print(report("before (1 process)", results["before"], pixels, 1), flush=True)
        results["after1"] = in_fresh_process(run_new, root, 1)
        print(report("after (1 process)", results["after1"], pixels, 1), flush=True)
        if args.workers > 1:
            results["afterN"] = in_fresh_process(run_new, root, args.workers)
            print(report(f"after ({args.workers} workers)", results["afterN"], pixels, args.workers), flush=True)
    if "before" in results:
        before = results["before"]
        for key, label in (("after1", "1 process"), ("afterN", f"{args.workers} workers")):
            if key in results:
                after = results[key]
                print(f"ratio after ({label}) / before: wall {before['wall_s'] / after['wall_s']:.2f}x, "
                      f"per CPU second {before['cpu_s'] / after['cpu_s']:.2f}x")


if __name__ == "__main__":
    main()
