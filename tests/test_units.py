"""Units (issue 20): a scene without metric reference says so, a scale_reference gives it metres,
eval_subset explains photos, and the export carries the registration verdict per sequence.

The photos-only scene is the small synthetic one without GPS, its Videos/ and Lidar/ removed and
`lidar: none`: the reconstruction's unit is then arbitrary. Metric claims are judged against the
synthetic truth (truth/dslr: camera poses and depth).
"""

import json
import logging
import shutil
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import yaml

from rdc.config import load_config
from rdc.errors import UserError
from rdc.geometry import scale_reference
from rdc.geometry.sim3 import Sim3
from rdc.io.cameras import read_camera_yaml
from rdc.io.dataset_yaml import describe, sequence_registration
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline
from rdc.steps.export import relative_to_first
from rdc.units import ARBITRARY, METRES, metric_reference

NO_REFERENCE = "NO METRIC REFERENCE"


@contextmanager
def captured_logs():
    """Every rdc record at INFO and above (a module fixture cannot use caplog)."""
    records = []
    handler = logging.Handler(logging.INFO)
    handler.emit = records.append
    logger = logging.getLogger("rdc")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield records
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def write_config(scene: Path, name: str, **sections) -> Path:
    config = yaml.safe_load((scene / "scene.yaml").read_text())
    config.update(sections)
    path = scene / name
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def run_pipeline(config_path: Path):
    with captured_logs() as records:
        Pipeline(load_config(config_path)).run()
    return records


@pytest.fixture(scope="module")
def photos_only(synth_small_no_gps, module_folder):
    """(scene folder, log records of its first full run, without any metric reference). The tests
    below rerun it with other configs in file order: those reading the first run's output come first."""
    scene = module_folder / "scene"
    shutil.copytree(synth_small_no_gps, scene, ignore=shutil.ignore_patterns("Videos", "Lidar"))  # photos only
    config = yaml.safe_load((scene / "scene.yaml").read_text())
    (scene / "scene.yaml").write_text(yaml.safe_dump({**config, "lidar": "none"}, sort_keys=False))
    return scene, run_pipeline(scene / "scene.yaml")


def true_centres(scene: Path) -> dict[str, np.ndarray]:
    names = (scene / "truth" / "dslr" / "frames.txt").read_text().split()
    poses = read_poses_txt(scene / "truth" / "dslr" / "cam_from_world.txt")
    return {name: -pose[:, :3].T @ pose[:, 3] for name, pose in zip(names, poses)}


def scale_against_truth(scene: Path) -> float:
    """Exported poses.txt over the truth's, as the ratio of the camera centres' spreads (first-frame
    relative poses: the same frame up to the reconstruction's error)."""
    ours = read_poses_txt(scene / "output" / "dslr" / "poses.txt")
    truth = relative_to_first(list(read_poses_txt(scene / "truth" / "dslr" / "cam_from_world.txt")))
    assert ours.shape == truth.shape and np.isfinite(ours).all()
    ours_spread, true_spread = (centre_spread(np.array([-p[:, :3].T @ p[:, 3] for p in poses])) for poses in (ours, truth))
    return ours_spread / true_spread


def centre_spread(centres: np.ndarray) -> float:
    return float(np.linalg.norm(centres - centres.mean(axis=0), axis=1).sum())


def depth_against_truth(scene: Path) -> float:
    """Median ratio of the exported ground-truth depth to the true depth, over every photo's GT pixels."""
    ratios = []
    for path in sorted((scene / "output" / "dslr").glob("*.npy")):
        ours, truth = np.load(path), np.load(scene / "truth" / "dslr" / path.name)
        valid = np.isfinite(ours) & np.isfinite(truth)
        ratios.append(ours[valid] / truth[valid])
    return float(np.median(np.concatenate(ratios)))


def dataset_yaml(scene: Path) -> dict:
    return yaml.safe_load((scene / "output" / "dataset.yaml").read_text())


# --- photos only, no reference ----------------------------------------------------------------------------


def test_photos_only_scene_exports_arbitrary_units_and_warns(photos_only):
    scene, records = photos_only
    description = dataset_yaml(scene)
    assert description["units"] == ARBITRARY and description["scale"]["source"] == "none"
    assert description["registration"]["method"] == "none"
    assert description["sequences"] == {"dslr": {"kind": "photos", "frames": 28}}
    warned = [r for r in records if NO_REFERENCE in r.getMessage()]
    assert [r.name for r in warned] == ["rdc.georegister", "rdc.eval_subset"]  # once at the start, once at the end
    assert all(r.levelno == logging.WARNING for r in warned)
    assert "scale_reference" in warned[0].getMessage() and "--align" in warned[1].getMessage()
    messages = " ".join(r.getMessage() for r in records)
    assert "will search" not in messages and "no video found" not in messages and "no Videos/ folder" in messages
    scale = scale_against_truth(scene)
    print(f"\nphotos only, no reference: exported scale / true scale = {scale:.4f}")
    assert abs(scale - 1) > 0.05  # what dataset.yaml says: not metres


def test_eval_subset_says_why_photos_are_left_out(photos_only):
    scene, records = photos_only
    report = json.loads((scene / "workspace" / "eval_subset" / "report.json").read_text())
    assert report["total"] == 0 and report["dslr"]["kept"] == 0 and report["dslr"]["frames"] == 28
    assert "include_photos" in report["reason"] and "include_photos" in report["dslr"]["left_out"]
    warning = next(r.getMessage() for r in records if r.name == "rdc.eval_subset" and r.levelno == logging.WARNING)
    assert "photos are not evaluation frames" in warning and "include_photos: true" in warning


def rdc_cli(*args):
    return subprocess.run([sys.executable, "-m", "rdc.cli", *map(str, args)], capture_output=True, text=True)


def test_eval_refuses_absolute_metrics_on_arbitrary_units(photos_only, tmp_path):
    scene, _ = photos_only
    output = scene / "output"
    refused = rdc_cli("eval", "--dataset", output, "--pred", f"same={output}", "--out", tmp_path / "r", "--workers", 1)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    assert "dataset.yaml" in refused.stderr and "--align" in refused.stderr
    aligned = rdc_cli("eval", "--dataset", output, "--pred", f"same={output}", "--out", tmp_path / "a",
                      "--workers", 1, "--align", "median")
    assert aligned.returncode == 0, aligned.stderr
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["settings"]["dataset_units"] == ARBITRARY
    assert summary["predictors"]["same"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)  # the GT scored against itself
    assert "not metric" in (tmp_path / "a" / "summary.md").read_text()


# --- scale_reference --------------------------------------------------------------------------------------


def test_baseline_gives_metres_within_one_percent(photos_only):
    scene, _ = photos_only
    centres = true_centres(scene)
    distance = float(np.linalg.norm(centres["IMG_0000"] - centres["IMG_0001"]))
    config = write_config(scene, "baseline.yaml", scale_reference={
        "kind": "baseline", "images": ["dslr/IMG_0000", "Pictures/dslr/IMG_0001.jpg"], "distance_m": distance})
    records = run_pipeline(config)
    assert not [r for r in records if NO_REFERENCE in r.getMessage()]
    description = dataset_yaml(scene)
    assert description["units"] == METRES and description["scale"]["source"] == "scale_reference"
    assert 0 < description["scale"]["relative_uncertainty"] < 0.01
    scale, depth = scale_against_truth(scene), depth_against_truth(scene)
    print(f"\nbaseline {distance:.3f} m: poses scale error {scale - 1:+.3%}, depth {depth - 1:+.3%}, "
          f"stated uncertainty {description['scale']['relative_uncertainty']:.3%}")
    assert abs(scale - 1) < 0.01 and abs(depth - 1) < 0.01


def marked_point(scene: Path, photo: str, pixel: tuple[int, int], count: int = 3) -> tuple[np.ndarray, dict]:
    """A scene point seen at `pixel` (column, row) of `photo`, and where it is in the photos that see
    it unoccluded (its true depth there within 1 %), as a user marking it would give them."""
    camera = read_camera_yaml(scene / "truth" / "dslr" / "camera.yaml")
    names = (scene / "truth" / "dslr" / "frames.txt").read_text().split()
    poses = dict(zip(names, read_poses_txt(scene / "truth" / "dslr" / "cam_from_world.txt")))
    column, row = pixel
    depth = np.load(scene / "truth" / "dslr" / f"{photo}.npy")[row, column]
    assert np.isfinite(depth)
    in_camera = camera.pixel_rays()[row, column] * depth
    point = poses[photo][:, :3].T @ (in_camera - poses[photo][:, 3])
    marks = {f"dslr/{photo}": [column + 0.5, row + 0.5]}
    for name in names:
        seen = poses[name][:, :3] @ point + poses[name][:, 3]
        if name == photo or seen[2] <= 0:
            continue
        u, v = camera.project(seen[None])[0]
        if not (0 <= u < camera.width and 0 <= v < camera.height):
            continue
        true_depth = np.load(scene / "truth" / "dslr" / f"{name}.npy")[int(v), int(u)]
        if abs(true_depth / seen[2] - 1) < 0.01 and len(marks) < count:
            marks[f"dslr/{name}"] = [float(u), float(v)]
    assert len(marks) >= 2
    return point, marks


@pytest.mark.slow  # a second scale-reference run; the baseline one is quick
def test_image_points_give_metres_within_one_percent(photos_only):
    scene, _ = photos_only
    a, marks_a = marked_point(scene, "IMG_0005", (120, 300))
    b, marks_b = marked_point(scene, "IMG_0005", (520, 300))
    distance = float(np.linalg.norm(a - b))
    config = write_config(scene, "points.yaml", scale_reference={
        "kind": "image_points", "point_a": marks_a, "point_b": marks_b, "distance_m": distance})
    run_pipeline(config)
    description = dataset_yaml(scene)
    assert description["units"] == METRES and description["scale"]["scale_reference"]["kind"] == "image_points"
    scale, depth = scale_against_truth(scene), depth_against_truth(scene)
    print(f"\nimage points {distance:.3f} m apart ({len(marks_a)} + {len(marks_b)} photos): poses scale error "
          f"{scale - 1:+.3%}, depth {depth - 1:+.3%}, stated uncertainty "
          f"{description['scale']['relative_uncertainty']:.3%}")
    assert abs(scale - 1) < 0.01 and abs(depth - 1) < 0.01


def test_include_photos_lists_the_photos(photos_only):
    scene, _ = photos_only
    run_pipeline(write_config(scene, "with_photos.yaml", eval_subset={"include_photos": True}))
    listed = (scene / "output" / "test_files.txt").read_text().split()
    truth = [f"dslr/{name}.jpg" for name in (scene / "truth" / "dslr" / "frames.txt").read_text().split()]
    assert listed == truth
    assert (scene / "output" / "fpv.txt").read_text() == ""  # photos have no flight-path vector
    report = json.loads((scene / "workspace" / "eval_subset" / "report.json").read_text())
    assert report["total"] == 28 and "reason" not in report


# --- bad scale_reference values: one line naming the key ---------------------------------------------------


def bad_reference_run(scene: Path, tmp_path: Path, reference: dict):
    """`rdc run --only georegister` on a copy of the workspace, with this scale_reference."""
    workspace = tmp_path / "workspace"
    shutil.copytree(scene / "workspace", workspace, symlinks=True)
    config = yaml.safe_load((scene / "scene.yaml").read_text())
    config.update(input=str(scene / "input"), workspace=str(workspace), output=str(tmp_path / "output"),
                  scale_reference=reference)
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(config))
    return rdc_cli("run", "--config", path, "--only", "georegister")


@pytest.mark.parametrize("reference, key", [
    ({"kind": "baseline", "images": ["dslr/IMG_0000", "dslr/IMG_9999"], "distance_m": 2.0}, "scale_reference.images"),
    ({"kind": "baseline", "images": ["dslr/IMG_0000", "dslr/IMG_0001"]}, "scale_reference.distance_m"),
    ({"kind": "image_points", "point_a": {"dslr/IMG_0000": [10, 10]}, "point_b": {}, "distance_m": 1.0},
     "scale_reference.point_a"),
])
def test_bad_scale_reference_is_one_line_naming_the_key(photos_only, tmp_path, reference, key):
    scene, _ = photos_only
    result = bad_reference_run(scene, tmp_path, reference)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]  # after the step's progress lines
    assert last.startswith(f"rdc: error: {key}") and result.stderr.count("rdc: error") == 1


def test_bad_image_points_are_named(photos_only):
    import pycolmap

    scene, _ = photos_only
    model = pycolmap.Reconstruction(str(scene / "workspace" / "sfm" / "model"))
    section = {"kind": "image_points", "distance_m": 1.0, "accuracy_m": 0.0, "images": []}
    outside = {**section, "point_a": {"dslr/IMG_0000": [700, 10], "dslr/IMG_0001": [10, 10]},
               "point_b": {"dslr/IMG_0000": [20, 10], "dslr/IMG_0001": [30, 10]}}
    with pytest.raises(UserError, match=r"scale_reference\.point_a\.dslr/IMG_0000: pixel \(700, 10\) is outside"):
        scale_reference.measure(model, outside, Sim3.identity())
    same_photo_twice = {**section, "point_a": {"dslr/IMG_0000": [100, 10], "dslr/IMG_0000.jpg": [100, 10]},
                        "point_b": {"dslr/IMG_0000": [20, 10], "dslr/IMG_0001": [30, 10]}}
    with pytest.raises(UserError, match=r"scale_reference\.point_a: the photos see it from nearly the same direction"):
        scale_reference.measure(model, same_photo_twice, Sim3.identity())
    with pytest.raises(UserError, match=r"scale_reference\.point_b: expected \[x, y, z\]"):
        scale_reference.check_form({**section, "kind": "model_points", "point_a": [0, 0, 0], "point_b": [1, 2]})


def test_model_points_scale_matches_the_truth(photos_only):
    import pycolmap

    scene, _ = photos_only
    model = pycolmap.Reconstruction(str(scene / "workspace" / "sfm" / "model"))  # never rescaled
    centres = {Path(model.image(i).name).stem: model.image(i).projection_center() for i in model.reg_image_ids()}
    truth = true_centres(scene)
    section = {"kind": "model_points", "point_a": centres["IMG_0003"].tolist(), "point_b": centres["IMG_0010"].tolist(),
               "distance_m": float(np.linalg.norm(truth["IMG_0003"] - truth["IMG_0010"])), "accuracy_m": 0.01,
               "images": []}
    measured = scale_reference.measure(model, section, Sim3.identity())
    names = sorted(truth)
    scale = measured["factor"] * centre_spread(np.array([centres[n] for n in names])) / centre_spread(
        np.array([truth[n] for n in names]))
    assert abs(scale - 1) < 0.01
    assert measured["relative_uncertainty"] == pytest.approx(0.01 / section["distance_m"])  # accuracy_m alone


# --- the decision and dataset.yaml's registration figures, on hand-made reports ----------------------------


def test_metric_reference_precedence():
    gps = {"georegistered": True, "inliers": 20, "residual_median_m": 0.8, "scale_relative_uncertainty": 0.01}
    measured = {"kind": "baseline", "distance_m": 2.0, "images": ["dslr/a", "dslr/b"], "relative_uncertainty": 0.002}
    assert metric_reference({**gps, "scale_reference": measured}, "auto")["source"] == "scan"
    with_reference = metric_reference({**gps, "scale_reference": measured}, "none")
    assert with_reference["source"] == "scale_reference" and with_reference["model_scale_from"] == "scale_reference"
    assert with_reference["relative_uncertainty"] == 0.002
    assert metric_reference(gps, "none")["source"] == "gps"
    nothing = metric_reference({"georegistered": False, "images_with_gps": 0}, "none")
    assert nothing["source"] == "none" and nothing["units"] == ARBITRARY


def test_per_sequence_registration_figures():
    rows = [{"photo": "pictures/dslr/a.jpg", "inliers": 50, "error_px": 1.0},
            {"photo": "pictures/dslr/b.jpg", "inliers": 40, "error_px": 5.0},
            {"photo": "pictures/dslr/c.jpg", "inliers": 0, "error_px": None},
            {"photo": "videos/orbit/frames/000012.jpg", "inliers": 30, "error_px": 2.0, "new_field": 1}]
    assert sequence_registration(rows, "dslr", 3.0) == {"photos_checked": 3, "photos_with_evidence": 2,
                                                        "photos_confirmed": 1, "median_error_px": 3.0}
    assert sequence_registration(rows, "orbit", 3.0) == {"photos_checked": 1, "photos_with_evidence": 1,
                                                         "photos_confirmed": 1, "median_error_px": 2.0}
    report = {"method": "gps + refinement", "photos": rows,
              "verdict": {"status": "weak", "reasons": ["2 of 4 photos confirm"], "photos_checked": 4,
                          "photos_with_evidence": 3, "photos_confirmed": 2, "median_error_px": 2.0,
                          "thresholds": {"max_error_px": 3.0}}}
    description = describe({"units": METRES, "source": "scan"}, report,
                           {"orbit": ("video", 60), "pass": ("video", 60), "dslr": ("photos", 28)})
    assert description["registration"]["verdict"] == "weak"
    assert description["registration"]["reasons"] == ["2 of 4 photos confirm"]
    assert description["sequences"]["pass"]["registration"]["photos_checked"] == 0
    assert description["sequences"]["dslr"]["registration"]["photos_confirmed"] == 1
    yaml.safe_dump(description)  # plain types only


# --- with a scan: the registration verdict in dataset.yaml ----------------------------------------------------


def test_scan_dataset_carries_the_registration_verdict(synth_small_rendered):
    # export alone: earlier tests rerun register_lidar, and re-rendering for this check costs minutes
    Pipeline(synth_small_rendered).run(only="export")
    output, workspace = Path(synth_small_rendered["output"]), Path(synth_small_rendered["workspace"])
    description = yaml.safe_load((output / "dataset.yaml").read_text())
    report = json.loads((workspace / "registration" / "report.json").read_text())
    assert description["units"] == METRES and description["scale"]["source"] == "scan"
    assert description["registration"]["verdict"] == report["verdict"]["status"]
    sequences = description["sequences"]
    assert {name: s["kind"] for name, s in sequences.items()} == {
        "flight_orbit": "video", "flight_pass": "video", "dslr": "photos"}
    checked = sum(s["registration"]["photos_checked"] for s in sequences.values())
    assert checked == description["registration"]["photos_checked"] == len(report["photos"])
    assert sequences["dslr"]["registration"]["photos_checked"] > 0
    # the GPS-scaled model against the scan: the GPS scale is metre-noise accurate, a few percent
    assert abs(description["scale"]["scan_check"]["scan_over_model"] - 1) < 0.1
