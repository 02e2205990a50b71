"""Evaluation throughput: pixels per second on a synthetic set of frames (default 1000 at 1242x375),
and the peak memory of the run.

    python benchmarks/eval.py [--frames 1000] [--distinct 100]

With --distinct below --frames, that many distinct frames are written and listed again and again
(test_files.txt) up to --frames: the streaming evaluation does the same work and keeps the same
state per frame, without 10k frames on disk (10000 frames: the < 2 GB RSS check of issue 8).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from rdc.eval.report import evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--distinct", type=int, default=None, help="distinct frames on disk (default: all)")
    args = parser.parse_args()
    distinct = min(args.distinct or args.frames, args.frames)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for folder in ("gt/seq", "pred/seq"):
            (tmp / folder).mkdir(parents=True)
        for i in range(distinct):
            gt = rng.uniform(1, 80, (375, 1242)).astype(np.float32)
            gt[rng.uniform(size=gt.shape) < 0.7] = np.inf  # lidar-like sparsity
            np.save(tmp / "gt" / "seq" / f"{i:06d}.npy", gt)
            np.save(tmp / "pred" / "seq" / f"{i:06d}.npy", np.where(np.isfinite(gt), gt, 20) * 1.05)
        listed = tmp / "test_files.txt"
        listed.write_text("".join(f"seq/{i % distinct:06d}.jpg\n" for i in range(args.frames)))
        start = time.perf_counter()
        summary = evaluate(tmp / "gt", {"pred": tmp / "pred"}, tmp / "report", listed)
        seconds = time.perf_counter() - start
    pixels = summary["pred"]["pixels"]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{args.frames} frames ({distinct} distinct), {pixels:,} valid pixels in {seconds:.1f} s: {pixels / seconds / 1e6:.2f} M valid "
          f"px/s, {args.frames * 375 * 1242 / seconds / 1e6:.2f} M px/s; peak memory {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
