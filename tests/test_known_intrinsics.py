"""Known intrinsics given as camera.yaml beside a photo group or a video."""

import subprocess
import sys

import pandas as pd
import pytest
import yaml

from rdc.errors import UserError
from rdc.io.cameras import intrinsics_fixed, read_known_camera
from rdc.steps.sfm import camera_for


def _write(path, data):
    path.write_text(yaml.safe_dump(data) if isinstance(data, dict) else data)
    return path


def test_a_camera_yaml_is_read_with_its_mode(tmp_path):
    path = _write(tmp_path / "camera.yaml", {"model": "OPENCV", "width": 640, "height": 480,
                                              "params": [500, 501, 320, 240, -0.1, 0.01, 0, 0], "mode": "prior"})
    camera, mode = read_known_camera(path, 640, 480)
    assert camera.params == (500, 501, 320, 240, -0.1, 0.01, 0, 0) and camera.model == "OPENCV"
    assert mode == "prior"
    path = _write(tmp_path / "camera.yaml", {"model": "PINHOLE", "width": 640, "height": 480,
                                              "params": [500, 500, 320, 240]})
    assert read_known_camera(path, 640, 480)[1] == "fixed"  # the default when given


@pytest.mark.parametrize("content, message", [
    ({"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 500, 320]}, "takes 4 params, got 3"),
    ({"model": "PINHOL", "width": 640, "height": 480, "params": [500, 500, 320, 240]}, "not a COLMAP camera model"),
    ({"model": "PINHOLE", "width": 800, "height": 600, "params": [500, 500, 400, 300]}, "800x600 but the images are 640x480"),
    ({"model": "PINHOLE", "width": 640, "params": [500, 500, 320, 240]}, "missing key 'height'"),
    ({"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 500, 320, 240], "mode": "loose"}, "mode 'loose'"),
    ({"model": "PINHOLE", "width": 640, "height": 480, "params": ["f", 500, 320, 240]}, "list of numbers"),
    ({"model": "PINHOLE", "width": 640, "height": 480, "params": [-5, 500, 320, 240]}, "focal length must be positive"),
    ("model: [PINHOLE\n", "not readable YAML"),
])
def test_a_bad_camera_yaml_is_a_one_line_error_naming_it(tmp_path, content, message):
    path = _write(tmp_path / "camera.yaml", content)
    with pytest.raises(UserError, match=message) as error:
        read_known_camera(path, 640, 480)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_camera_yaml_modes_and_the_config_decide_what_is_fixed():
    rows = lambda mode: pd.DataFrame({"camera_model": ["PINHOLE"], "camera_params": ["500 500 320 240"],  # noqa: E731
                                      "camera_mode": [mode]})
    assert camera_for(rows("fixed"), "OPENCV", "prior") == {"model": "PINHOLE", "params": "500,500,320,240",
                                                            "known": True, "fixed": True}
    assert camera_for(rows("prior"), "OPENCV", "fixed")["fixed"] is False  # the file says prior
    assert camera_for(rows(""), "OPENCV", "fixed")["fixed"] is True  # metadata intrinsics follow the config
    assert intrinsics_fixed(rows("fixed"), "prior") and not intrinsics_fixed(rows("prior"), "fixed")  # localize_videos
    unknown = pd.DataFrame({"camera_model": [""], "camera_params": [""], "camera_mode": [""]})
    assert camera_for(unknown, "OPENCV", "fixed") == {"model": "OPENCV", "params": "", "known": False, "fixed": False}


def test_a_bad_camera_yaml_stops_the_run_with_one_line(synth_small, tmp_path):
    """Through the CLI: exit code 2, one line naming the file, no traceback, nothing written."""
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(synth_small / "input" / "Pictures", scene / "input" / "Pictures")
    _write(scene / "input" / "Pictures" / "dslr" / "camera.yaml",
           {"model": "PINHOLE", "width": 1024, "height": 768, "params": [500, 500, 320, 240]})
    (scene / "scene.yaml").write_text(yaml.safe_dump({"input": "input", "workspace": "ws", "output": "out",
                                                      "lidar": "none"}))
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(scene / "scene.yaml"),
                             "--until", "prepare_pictures"], capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "camera.yaml" in lines[0] and "1024x768 but the images are 640x480" in lines[0]
    assert "Traceback" not in result.stderr
    assert not (scene / "ws" / "pictures").exists()
