"""Start-up time of the quick commands: each run in a fresh interpreter, as a user types it.

    python benchmarks/cli_startup.py [--repeat 5] [--tree DIR]

Prints, per command, the median wall time and CPU time (user + system) of `--repeat` runs, and the
slowest: the first of them is as cold as the file cache allows. `--tree DIR` times the rdc of another
checkout (a `git worktree add /tmp/before HEAD~5`, say) on the same machine, for a before/after. The
status and check run on the `small` synthetic scene, generated once into a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = (("--help",), ("run", "--help"), ("steps",), ("status", "--config", "SCENE"),
            ("check", "--config", "SCENE"))


def timed(argv: list[str], env: dict, cwd: str) -> tuple[float, float]:
    """(wall s, CPU s) of one `python -m rdc.cli ARGV` in a fresh process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "rdc.cli", *argv], capture_output=True, env=env, cwd=cwd)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode not in (0, 2):
        raise SystemExit(f"rdc {' '.join(argv)} failed: {result.stderr.decode()[-500:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--tree", help="the repository root of another checkout to time instead")
    args = parser.parse_args()
    env = dict(os.environ)
    tree = Path(args.tree or Path(__file__).parents[1]).resolve()
    env["PYTHONPATH"] = str(tree)  # python -m runs from the tree: its rdc comes first
    with tempfile.TemporaryDirectory() as tmp:
        from rdc.synth.generate import generate

        generate(Path(tmp), preset="small", seed=3)
        scene = str(Path(tmp) / "scene.yaml")
        print(f"{'command':<34} {'wall median':>12} {'wall max':>9} {'CPU median':>11}   ({args.repeat} runs, "
              f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f})")
        for command in COMMANDS:
            argv = [scene if a == "SCENE" else a for a in command]
            runs = [timed(argv, env, str(tree)) for _ in range(args.repeat)]
            walls, cpus = [w for w, _ in runs], [c for _, c in runs]
            label = "rdc " + " ".join("scene.yaml" if a == "SCENE" else a for a in command)
            print(f"{label:<34} {statistics.median(walls):10.2f} s {max(walls):7.2f} s "
                  f"{statistics.median(cpus):9.2f} s")


if __name__ == "__main__":
    main()
