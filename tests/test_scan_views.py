"""Candidate views of a scan for photos with no pose to start from (rdc.geometry.scan_views), on
cases whose answer is known by construction."""

import numpy as np

from rdc.geometry.poses import camera_center
from rdc.geometry.scan_views import looking_along, scanner_viewpoints


def test_a_view_looking_along_a_direction_stands_at_its_position():
    direction = np.array([1.0, 2.0, -2.0])
    pose = looking_along(np.array([3.0, -1.0, 0.5]), direction)
    rotation = pose[:, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(rotation), 1.0)
    np.testing.assert_allclose(camera_center(pose), [3.0, -1.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(rotation[2], direction / 3.0, atol=1e-12)  # the optical axis, world frame


def test_a_camera_like_sensor_looks_one_way_and_a_tripod_all_around():
    """Sensor A at the origin saw a square patch of the plane z = 2 centred on its axis: one view,
    along +z. Sensor B at (5, 0, 0) saw six equal patches on the six axes around it (a tripod
    scanner): six views, along those axes. Positions within a cell are one viewpoint (A's points
    were seen from two positions 1 cm apart, alternately: their mean)."""
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, 11), np.linspace(-0.5, 0.5, 11))
    patch = np.stack([u.ravel(), v.ravel(), np.full(u.size, 2.0)], axis=1)
    sensor_a = np.where(np.arange(len(patch))[:, None] % 2 == 0, [0.0, 0.0, 0.0], [0.01, 0.0, 0.0])
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    around = np.concatenate([np.array([5.0, 0.0, 0.0]) + 3.0 * axis + 0.1 * np.c_[u.ravel(), v.ravel(), u.ravel()] @
                             np.diag(1.0 - np.abs(axis)) for axis in axes])
    xyz = np.concatenate([patch, around])
    sensor = np.concatenate([sensor_a, np.tile([5.0, 0.0, 0.0], (len(around), 1))])
    views = scanner_viewpoints(sensor, xyz, cell_m=0.5)
    at_a = [d for p, d in views if np.linalg.norm(p) < 0.1]
    at_b = [d for p, d in views if np.linalg.norm(p - [5.0, 0.0, 0.0]) < 1e-9]
    assert len(views) == 7 and len(at_a) == 1 and len(at_b) == 6
    a_position = next(p for p, _ in views if np.linalg.norm(p) < 0.1)
    np.testing.assert_allclose(a_position, [60 * 0.01 / 121, 0.0, 0.0], atol=1e-12)  # 60 of 121 at 1 cm
    np.testing.assert_allclose(at_a[0], [0.0, 0.0, 1.0], atol=5e-3)  # its rays' mean: 5e-3 off the axis at most
    for axis in axes:
        assert max(float(d @ axis) for d in at_b) > 0.999, axis
