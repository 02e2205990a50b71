"""Ingest speed: points per second of rdc's cloud reader and of the whole prepare_lidar step, for a
10M-point LAS, each as a ratio to a bare laspy read of the same file.

    python benchmarks/ingest.py [--points 10000000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

from rdc.config import validate
from rdc.io.las import write_las
from rdc.io.pointcloud import read_point_cloud
from rdc.pipeline import Pipeline


def make_las(path: Path, n_points: int) -> None:
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 200, (n_points, 2)), rng.normal(0, 0.05, n_points)]
    write_las(path, ground + np.array([652_000.0, 6_862_000.0, 40.0]), rng.uniform(0, 1, (n_points, 3)))


def timed(fn):
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "input" / "Lidar").mkdir(parents=True)
        las_path = root / "input" / "Lidar" / "cloud.las"
        make_las(las_path, args.points)
        n = args.points

        def bare():
            las = laspy.read(str(las_path))
            np.stack([las.x, las.y, las.z], 1)

        t_bare = timed(bare)
        t_reader = timed(lambda: read_point_cloud(las_path))
        config = validate({"input": "input"}, root)
        t_step = timed(lambda: Pipeline(config).run(only="prepare_lidar"))
        print(f"points: {n:,}")
        print(f"bare laspy read + xyz:       {t_bare:7.2f} s  {n / t_bare / 1e6:6.2f} Mpts/s")
        print(f"rdc read_point_cloud:        {t_reader:7.2f} s  {n / t_reader / 1e6:6.2f} Mpts/s"
              f"  ratio to bare {t_bare / t_reader:.2f}")
        print(f"prepare_lidar (read, centroid, outliers, PLY): {t_step:7.2f} s  {n / t_step / 1e6:6.2f} Mpts/s"
              f"  ratio to bare {t_bare / t_step:.3f}")


if __name__ == "__main__":
    main()
