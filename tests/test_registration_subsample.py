"""register_lidar's ICP on a voxel subsample of the scan (register_lidar.icp_voxel_factor): the
same registration as on the whole scan, to far below a millimetre."""

import numpy as np
from scipy.spatial.transform import Rotation

from rdc.config import SCHEMA
from rdc.geometry.cloud_ops import ScanTarget, registration_target
from rdc.geometry.scan_registration import fine_registration
from rdc.geometry.sim3 import Sim3


def surface(density: float, rng: np.random.Generator) -> np.ndarray:
    """Points on a 4 x 4 m room (floor, three walls 2 m high, a box, a column), `density` a square
    metre, uniformly, 3 mm of noise."""
    def patch(area, to_xyz):
        u = rng.random((rng.poisson(area * density), 2))
        return to_xyz(u[:, 0], u[:, 1])

    parts = [patch(16, lambda u, v: np.c_[4 * u - 2, 4 * v - 2, 0 * u]),
             patch(8, lambda u, v: np.c_[0 * u - 2, 4 * u - 2, 2 * v]),
             patch(8, lambda u, v: np.c_[4 * u - 2, 0 * u + 2, 2 * v]),
             patch(8, lambda u, v: np.c_[0 * u + 2, 4 * u - 2, 2 * v]),
             patch(1.2, lambda u, v: np.c_[0.2 + 0.6 * u, -1 + 0 * u, 0.8 * v]),
             patch(1.2, lambda u, v: np.c_[0.8 + 0 * u, -1 + 0.6 * u, 0.8 * v]),
             patch(0.36, lambda u, v: np.c_[0.2 + 0.6 * u, -1 + 0.6 * v, 0.8 + 0 * u]),
             patch(3.8, lambda u, v: np.c_[-1 + 0.3 * np.cos(2 * np.pi * u), 1 + 0.3 * np.sin(2 * np.pi * u), 2 * v])]
    points = np.vstack(parts)
    return points + rng.normal(0, 0.003, points.shape)


def test_the_subsampled_target_gives_the_full_resolution_registration(caplog):
    import logging

    from rdc.progress import progress

    section = {key: option.default for key, option in SCHEMA["register_lidar"].items()}
    rng = np.random.default_rng(0)
    scan = surface(5_000, rng)  # 1.4 cm apart
    model = surface(100, rng)
    model += rng.normal(0, 0.01, model.shape)  # an SfM's points: a centimetre off
    truth = Sim3(1.01, Rotation.from_rotvec(np.radians([0.8, -0.5, 0.6])).as_matrix(), np.array([0.2, -0.15, 0.1]))
    source = truth.inverse().apply(model)
    spacing = 0.014
    full = registration_target(scan, spacing, 0.0)
    voxel = section["icp_voxel_factor"] * section["final_distance_m"]
    sample = registration_target(scan, spacing, voxel)
    assert isinstance(sample, ScanTarget) and len(sample.points) < len(scan) / 4
    # the full-resolution normals near the reconstruction are the whole cloud's
    index = np.arange(0, len(scan), 97)
    sample.near(scan[:1], 0.01)
    assert np.abs((sample.normals_at(index) * np.asarray(full.normals)[index]).sum(axis=1)).min() > 0.999
    expected, _ = fine_registration(source, full, np.eye(4), section, spacing)
    with caplog.at_level(logging.DEBUG, logger="rdc"):
        found, details = fine_registration(source, sample, np.eye(4), section, spacing, progress)
    assert details["icp"][-1].get("full_resolution")
    # its progress: a line per stage in the log, and the stages counted against their number known beforehand
    stages = len(details["icp"])
    assert sum(m.startswith("ICP at ") for m in caplog.messages) == stages > 5
    assert f"ICP stages: {stages}/{stages} stage (100 %)" in caplog.messages[-1]
    # at the model's centroid and at cameras 5 m around it
    probes = np.vstack([source.mean(axis=0), source.mean(axis=0) + 5 * Rotation.random(8, 0).apply([1, 0, 0])])
    difference = np.linalg.norm(Sim3.from_matrix(found).apply(probes) - Sim3.from_matrix(expected).apply(probes), axis=1)
    assert difference.max() < 0.5e-3, difference
    assert np.linalg.norm(Sim3.from_matrix(found).apply(probes[:1]) - truth.apply(probes[:1])) < 5e-3
