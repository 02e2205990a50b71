import json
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


def test_run_status_and_log_file(tmp_path, shared_data):
    (tmp_path / "input" / "Lidar").mkdir(parents=True)
    (tmp_path / "input" / "Lidar" / "simple.las").symlink_to(shared_data / "lidar" / "simple.las")
    config = tmp_path / "scene.yaml"
    config.write_text("input: input\n")
    log = tmp_path / "run.log"
    result = rdc("run", "--config", str(config), "--only", "prepare_lidar", "--log", str(log))
    assert result.returncode == 0, result.stderr
    assert "ran 1 step(s): prepare_lidar" in result.stdout
    assert "prepare_lidar: done" in result.stderr  # the terminal keeps rdc's own lines
    assert "prepare_lidar: done" in log.read_text()
    # what the step took beside rdc check's estimate, on the terminal and in the log
    manifest = json.loads((tmp_path / "workspace" / ".rdc" / "prepare_lidar.json").read_text())
    table = result.stdout.split("against rdc check's estimates")[1].splitlines()
    assert table[1].split() == ["step", "time", "estimated", "peak", "memory", "estimated"]
    row = table[2].split()
    assert row[0] == "prepare_lidar" and row[-4:-2] == [f"{manifest['peak_rss_gb']:.2f}", "GB"] and row[-1] == "GB"
    assert float(row[-2]) > 0
    assert "against rdc check's estimates:\n" + "\n".join(table[1:3]) in log.read_text()
    status = rdc("status", "--config", str(config))
    lines = dict(line.split(None, 1) for line in status.stdout.splitlines())
    assert lines["prepare_lidar"].strip() == "done"
    assert lines["sfm"].strip().startswith("pending")


def test_synth_offers_every_preset():
    """`rdc synth --preset` lists exactly the generator's presets (large included)."""
    from rdc.cli import build_parser
    from rdc.synth.generate import PRESETS

    synth = build_parser()._subparsers._group_actions[0].choices["synth"]
    preset = next(action for action in synth._actions if action.dest == "preset")
    assert set(preset.choices) == set(PRESETS)
