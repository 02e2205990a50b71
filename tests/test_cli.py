import subprocess
import sys

import yaml


def rdc(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rdc.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_help_steps_and_defaults():
    assert rdc("--help").returncode == 0
    steps = rdc("steps")
    assert steps.returncode == 0
    defaults = rdc("config", "--defaults")
    assert defaults.returncode == 0
    assert yaml.safe_load(defaults.stdout)["crs"] == "EPSG:2154"


def test_config_error_is_one_line_without_traceback(tmp_path):
    config = tmp_path / "scene.yaml"
    config.write_text("input: data\nworkspce: ws\n")
    result = rdc("status", "--config", str(config))
    assert result.returncode == 2
    assert result.stderr.strip() == "rdc: error: workspce: unknown key (did you mean 'workspace'?)"
    assert "Traceback" not in result.stderr


def test_missing_config_file(tmp_path):
    result = rdc("run", "--config", str(tmp_path / "nope.yaml"))
    assert result.returncode == 2 and "config file not found" in result.stderr


def test_verbosity_before_and_after_the_command(tmp_path):
    assert rdc("-v", "steps").returncode == 0
    assert rdc("steps", "-vv").returncode == 0
