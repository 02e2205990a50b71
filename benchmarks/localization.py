"""Localization cost against frame count: the same flight filmed at f and 2f fps (N and 2N frames),
localized against the same photo-only model. Prints the time per frame, t(2N)/t(N) (goal <= 2.2)
and each run's peak memory.

    python benchmarks/localization.py [--frames 60]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.synth import trajectories
from rdc.synth.generate import GpsNoise, generate, noisy_metadata, sequences_for, PRESETS, render_sequence
from rdc.synth.render import Renderer
from rdc.synth.scene import build_scene


def make_video_scene(base: Path, root: Path, frames: int, fps: float, seed: int) -> None:
    """`base`'s photos and scan, plus one orbit video of `frames` frames at `fps`."""
    (root / "input").mkdir(parents=True)
    for sub in ("Pictures", "Lidar"):
        shutil.copytree(base / "input" / sub, root / "input" / sub)
    rng = np.random.default_rng(seed)
    scene = build_scene(np.random.default_rng(seed))
    camera = sequences_for(PRESETS["small"])[1].camera
    seq = trajectories.Sequence("bench", "video", camera, [f"{i:06d}" for i in range(frames)],
                                trajectories.orbit_video(frames), fps)
    render_sequence(Renderer(scene), seq, root / "input", root / "truth", rng)
    noisy_metadata(seq, rng, GpsNoise()).to_csv(root / "input" / "Videos" / "bench_metadata.csv", index=False)
    (root / "scene.yaml").write_text("input: input\ncrs: EPSG:2154\nsample_frames:\n  total_frames: 28\n")


PEAK = ("import resource, sys; from rdc.cli import main; code = main(sys.argv[1:]); "
        "print('PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(code)")


def rdc(*args: str) -> tuple[float, float]:
    """Wall time and the peak resident memory (MB) of one rdc command in its own process."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", PEAK, *args], check=True, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    peak_kb = next(int(line.split()[1]) for line in done.stderr.splitlines() if line.startswith("PEAK_KB"))
    return time.perf_counter() - start, peak_kb / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate(tmp / "base", preset="small", seed=0)
        results = {}
        for label, frames, fps in (("N", args.frames, 10.0), ("2N", 2 * args.frames, 20.0)):
            root = tmp / label
            make_video_scene(tmp / "base", root, frames, fps, seed=0)
            config = str(root / "scene.yaml")
            rdc("run", "--config", config, "--until", "georegister")
            seconds, peak_mb = rdc("run", "--config", config, "--only", "localize_videos")
            table = pd.read_csv(root / "workspace" / "localized" / "bench" / "localization.csv")
            results[label] = (frames, seconds)
            print(f"{label:>2}: {frames} frames, {seconds:6.1f} s, {seconds / frames * 1000:6.0f} ms/frame, "
                  f"localized {int((table.source != 'failed').sum())}, peak memory {peak_mb:.0f} MB")
        ratio = results["2N"][1] / results["N"][1]
        print(f"t(2N)/t(N) = {ratio:.2f} (goal <= 2.2)")


if __name__ == "__main__":
    main()
