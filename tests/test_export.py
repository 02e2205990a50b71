"""The exported dataset: KITTI poses against the truth's relative poses, files per frame."""

from pathlib import Path

import numpy as np
import pytest

from rdc.geometry.poses import rotation_angle_deg
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline
from rdc.steps.export import kitti_png, relative_to_first


@pytest.fixture(scope="module")
def exported(synth_small_rendered):
    Pipeline(synth_small_rendered).run(until="export")
    return Path(synth_small_rendered["output"])


@pytest.mark.parametrize("sequence", ["flight_orbit", "flight_pass"])
def test_kitti_poses_match_the_truth_in_metres(synth_small, exported, sequence, capsys):
    ours = read_poses_txt(exported / sequence / "poses.txt")
    truth = relative_to_first(list(read_poses_txt(synth_small / "truth" / sequence / "cam_from_world.txt")))
    assert ours.shape == truth.shape == (60, 3, 4)
    valid = np.isfinite(ours).all(axis=(1, 2))
    assert valid.mean() >= 0.98
    translation = np.linalg.norm(ours[valid, :, 3] - truth[valid, :, 3], axis=1)
    rotation = [rotation_angle_deg(a[:, :3], b[:, :3]) for a, b in zip(ours[valid], truth[valid])]
    with capsys.disabled():
        print(f"\n{sequence} poses.txt vs truth (no alignment: metric, first-frame relative): translation "
              f"median {np.median(translation) * 1000:.1f} mm, rotation median {np.median(rotation):.3f} deg")
    assert np.median(translation) < 0.03 and np.median(rotation) < 0.3


def test_files_per_frame(exported):
    for sequence, count in (("flight_orbit", 60), ("dslr", 28)):
        folder = exported / sequence
        assert len(list(folder.glob("*.npy"))) == count and len(list(folder.glob("*.jpg"))) == count
        intrinsics = np.loadtxt(folder / "intrinsics.txt")
        assert intrinsics.shape == (3, 3) and intrinsics[2, 2] == 1
        assert (folder / "camera.yaml").is_file() and (folder / "not_registered.txt").is_file()
    assert (exported / "flight_orbit" / "metadata.csv").is_file()


def test_kitti_png_encoding():
    depth = np.array([[1.0, np.inf], [0.0, 80.25]], np.float32)
    png = kitti_png(depth)
    assert png.dtype == np.uint16 and png.tolist() == [[256, 0], [0, 20544]]
