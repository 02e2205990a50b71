"""The terminal experience: quiet native libraries, --version, help, rdc check, progress, status, the
visualization frame and the pinhole export (issue 17)."""

import logging
import re
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from rdc.cli import main
from rdc.geometry.camera import CameraModel
from rdc.log import human, native_output_to, setup_logging

ROOT = Path(__file__).resolve().parents[1]
GLOG_LINE = re.compile(r"^[IWE]\d{8} [\d:.]+ +\d+ \w+\.cc:\d+\]", re.M)


@pytest.fixture(autouse=True)
def fresh_logging():
    """Each test here sets up logging as a command would; afterwards the "rdc" logger (and COLMAP's log
    level) is as pytest found it."""
    import pycolmap

    native_level = pycolmap.logging.minloglevel
    yield
    pycolmap.logging.minloglevel = native_level
    root = logging.getLogger("rdc")
    for handler in list(root.handlers):
        root.removeHandler(handler)
        handler.close()
    root.propagate = True
    root.setLevel(logging.NOTSET)


@pytest.fixture
def two_images(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(2):
        texture = cv2.GaussianBlur(rng.random((120, 160)), (5, 5), 2)
        cv2.imwrite(str(folder / f"{i}.jpg"), (texture * 255).astype(np.uint8))
    return folder


def extract(folder: Path, database: Path) -> None:
    import pycolmap

    pycolmap.extract_features(database, folder)


def test_native_lines_go_to_the_log_not_the_terminal(two_images, tmp_path, capfd):
    log_file = tmp_path / "logs" / "rdc.log"
    setup_logging(0, log_file)
    with native_output_to(log_file):
        logging.getLogger("rdc.test").info("our own line")
        print("a print")
        extract(two_images, tmp_path / "db.db")
    captured = capfd.readouterr()
    assert not GLOG_LINE.search(captured.err) and not GLOG_LINE.search(captured.out)
    assert "our own line" in captured.err and "a print" in captured.out
    assert GLOG_LINE.search(log_file.read_text()) and "Feature extraction" in log_file.read_text()


def test_native_lines_on_the_terminal_with_vv(two_images, tmp_path, capfd):
    setup_logging(2, None)
    extract(two_images, tmp_path / "db.db")
    assert GLOG_LINE.search(capfd.readouterr().err)


def test_version_is_the_package_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out.strip() == f"rdc {declared}"


def test_help_lists_steps_defaults_and_examples(capsys):
    from rdc.pipeline import default_steps

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    assert all(step.name in text for step in default_steps()) and "examples:" in text
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    assert "(default: rdc)" in capsys.readouterr().out.replace("\n", " ").replace("  ", " ")


def test_check_reports_the_small_scene(synth_small, tmp_path, capsys):
    assert main(["check", "--config", str(synth_small / "scene.yaml"), "--log", str(tmp_path / "log")]) == 0
    text = capsys.readouterr().out
    assert "scan.las: 200,000 points" in text  # the synthetic scan's size (rdc.synth: 200000 points)
    for video in ("flight_orbit", "flight_pass"):
        frames = len((synth_small / "truth" / video / "frames.txt").read_text().split())
        assert f"{video}.mp4: {frames} frames" in text and f"{video}_metadata.csv: {frames} rows, GPS on 100 %" in text
    assert re.search(r"disk: [\d.]+ GB", text) and re.search(r"time: about \d+ (s|min)", text)
    assert "ready to run" in text


def test_status_says_running_while_a_step_runs(tmp_path):
    from rdc.pipeline import Pipeline
    from rdc.step import Step
    from toy_steps import TOY_STEPS, toy_config

    seen = {}
    config = toy_config(tmp_path)
    (tmp_path / "input").mkdir()
    (tmp_path / "input" / "numbers.txt").write_text("1 2 3")

    def watching(ctx):
        seen.update({s.step.name: s.state for s in Pipeline(config, steps).states()})
        ctx.output("count.txt").write_text("3")

    steps = [Step("count", "count", watching, config_keys=("toy",), writes=("count.txt",)), *TOY_STEPS[1:]]
    Pipeline(config, steps).run(until="count")
    assert seen["count"] == "running" and seen["double"] == "pending"
    assert Pipeline(config, steps).state("count").state == "done"


def test_progress_off_a_terminal_writes_counted_log_lines(caplog):
    from rdc.progress import progress

    with caplog.at_level(logging.DEBUG, logger="rdc.progress"):
        assert sum(progress(range(5), "frames test", unit="frame")) == 10
    assert any("frames test: 5/5 frame (100 %)" in r.getMessage() for r in caplog.records)


def test_numbers_for_people():
    assert human(0.123456789012) == "0.123" and human(1234567) == "1,234,567"
    assert human({"scale": 1.028700539, "points": 10283}) == "scale: 1.03, points: 10,283"


def test_visualization_frame_has_labels_and_a_matching_colour_bar():
    from rdc.io.visualize import colorize, grid_frame

    height, width = 240, 320
    image = np.full((height, width, 3), 128, np.uint8)
    depth = np.full((height, width), np.inf, np.float32)
    occlusion = np.full((height, width), 10.0, np.float32)
    plain = grid_frame(image, depth, occlusion, 2.0, 40.0, False)
    named = grid_frame(image, depth, occlusion, 2.0, 40.0, False, name="flight_orbit/000012")
    cell_h, cell_w = plain.shape[0] // 2, plain.shape[1] // 2
    # The image cell is flat grey but for its label (top) and frame name (bottom): white text on black.
    top_left = plain[:cell_h // 4, :cell_w // 2]
    assert (top_left >= 200).all(axis=2).any() and (top_left == 0).all(axis=2).any()
    assert (named[cell_h // 2:cell_h, :cell_w] != plain[cell_h // 2:cell_h, :cell_w]).any()
    # The ground-truth cell is black (no GT) but for the bar: its ends are the colours of far and near.
    bar_row = plain[cell_h - cell_h // 24 // 2 - max(4, cell_w // 20) - 1, cell_w:]
    coloured = bar_row[bar_row.any(axis=1)]
    far_colour = colorize(np.array([[40.0]]), 2.0, 40.0, cv2.COLORMAP_RAINBOW)[0, 0]
    near_colour = colorize(np.array([[2.0]]), 2.0, 40.0, cv2.COLORMAP_RAINBOW)[0, 0]
    assert np.abs(coloured[0].astype(int) - far_colour).max() <= 8
    assert np.abs(coloured[-1].astype(int) - near_colour).max() <= 8


def tilted_plane_depth(camera: CameraModel) -> np.ndarray:
    """Camera z of the plane z = 5 + 0.5 x seen by every pixel of `camera` (exact, per pixel ray)."""
    rays = camera.pixel_rays()
    return (5.0 / (1.0 - 0.5 * rays[..., 0])).astype(np.float32)


def test_pinhole_export_matches_a_pinhole_rendering(tmp_path):
    from rdc.io.cameras import read_camera_yaml, write_camera_yaml
    from rdc.io.undistort import undistort_sequence

    distorted = CameraModel("OPENCV", 160, 120, (150.0, 152.0, 81.0, 59.0, -0.25, 0.08, 0.001, -0.001))
    pinhole = CameraModel("PINHOLE", 160, 120, (150.0, 152.0, 81.0, 59.0))
    source = tmp_path / "flight" 
    source.mkdir()
    write_camera_yaml(source / "camera.yaml", distorted)
    (source / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    depth = tilted_plane_depth(distorted)
    np.save(source / "000000.npy", depth)
    stripes = ((np.arange(160) // 8) % 2 * 255).astype(np.uint8)
    cv2.imwrite(str(source / "000000.jpg"), np.repeat(stripes[None, :], 120, axis=0))
    assert undistort_sequence(source) == 1
    target = tmp_path / "flight_pinhole"
    assert read_camera_yaml(target / "camera.yaml") == pinhole
    assert np.loadtxt(target / "intrinsics.txt").tolist() == [[150, 0, 81], [0, 152, 59], [0, 0, 1]]
    assert (target / "poses.txt").read_text() == (source / "poses.txt").read_text()
    assert cv2.imread(str(target / "000000.jpg")).shape[:2] == (120, 160)
    undistorted = np.load(target / "000000.npy")
    truth = tilted_plane_depth(pinhole)
    inside = np.isfinite(undistorted)
    assert inside.mean() > 0.85
    # nearest-pixel resampling: within the depth change of about one pixel (0.5 / 150 / (1 - 0.5 x), < 0.6 %),
    # several times closer to the pinhole rendering than the distorted map is
    error = np.abs(undistorted[inside] / truth[inside] - 1)
    assert np.median(error) < 0.002 and error.max() < 0.008
    assert np.abs(depth / truth - 1).max() > 3 * error.max()


def readme_set_up_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    set_up = text[text.index("## Set up"):text.index("## Use")]
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", set_up, re.S)]


def test_ci_runs_exactly_the_readme_commands():
    commands = readme_set_up_commands()
    assert len(commands) == 2  # install, test
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert ci[-2:] == commands


def test_licence_is_mit():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "WITHOUT WARRANTY OF ANY KIND" in text


def test_logging_still_works_after_a_command_run_in_process(capsys, tmp_path):
    """main() inside a test (no real terminal to swap): its handlers keep a stream afterwards."""
    assert main(["metadata", "--from", "gpx", str(tmp_path / "missing.gpx"), "--frames", "2", "--fps", "1"]) != 0
    logging.getLogger("rdc.test").info("after the command")
    err = capsys.readouterr().err
    assert "after the command" in err and "Logging error" not in err
