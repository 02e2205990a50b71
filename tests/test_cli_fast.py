"""The quick commands (issue 27): `rdc steps`, `rdc status`, `rdc run --help` import no heavy library;
a run that cannot start says why in one line, before the check, and writes nothing. Their timings
are in benchmarks/cli_startup.py (no timed assert here)."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from one_line import assert_one_line_error
from rdc.errors import UserError

HEAVY = ("pycolmap", "open3d", "cv2", "scipy", "matplotlib", "pandas", "numba", "sklearn", "laspy")


def rdc(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rdc.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


@pytest.fixture
def scene(tmp_path):
    """A config whose input holds nothing yet: valid, and quick to check."""
    (tmp_path / "input").mkdir()
    config = tmp_path / "scene.yaml"
    config.write_text("input: input\nworkspace: workspace\noutput: output\ncrs: EPSG:2154\nlidar: none\n")
    return config


def heavy_modules_loaded_by(code: str) -> list[str]:
    """The heavy libraries loaded once `code` ran in a fresh interpreter."""
    code += f"\nimport json, sys\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.splitlines()[-1])


def heavy_modules_after(argv: list[str]) -> list[str]:
    """The heavy libraries loaded once `rdc ARGV` ran in a fresh interpreter."""
    return heavy_modules_loaded_by("import contextlib, io\nfrom rdc.cli import main\n"
                                   "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
                                   f"    main({argv!r})")


@pytest.mark.parametrize("argv", [["steps"], ["run", "--help"], ["--help"], ["status", "--config", "SCENE"]])
def test_quick_commands_import_no_heavy_library(argv, scene):
    argv = [str(scene) if a == "SCENE" else a for a in argv]
    assert heavy_modules_after(argv) == []


def test_the_light_step_records_are_the_steps_own():
    from rdc.steps import ALL_STEPS
    from rdc.steps.catalog import light_steps

    light = light_steps()
    assert [s.name for s in light] == [s.name for s in ALL_STEPS]
    for quick, real in zip(light, ALL_STEPS):
        for f in dataclasses.fields(real):
            value = getattr(quick, f.name)
            if f.name == "run":
                value = value.resolve()
            elif f.name == "partial_reads":
                value = tuple((artifact, function.resolve()) for artifact, function in value)
            assert value == getattr(real, f.name), (real.name, f.name)


def test_steps_lists_every_step_in_order():
    from rdc.steps import MODULES

    result = rdc("steps")
    assert result.returncode == 0
    names = [line.split()[1] for line in result.stdout.splitlines()]
    assert names == list(MODULES)


def test_an_unknown_step_is_one_line_with_the_closest_name_before_the_check(scene):
    for option in ("--only", "--from", "--until"):
        result = rdc("run", "--config", str(scene), option, "sfn")
        assert_one_line_error(result, f"{option} sfn: no such step", "did you mean sfm?")
        assert "check:" not in result.stderr  # the pre-flight check did not run
    assert not (scene.parent / "workspace").exists()


def test_an_unknown_command_names_the_closest():
    result = rdc("stauts")
    assert_one_line_error(result, "unknown command 'stauts'", "did you mean status?")
    assert not result.stdout


def test_a_run_that_cannot_start_writes_nothing(tmp_path):
    config = tmp_path / "scene.yaml"
    config.write_text("input: missing\nworkspace: workspace\noutput: output\ncrs: EPSG:2154\n")
    result = rdc("run", "--config", str(config))
    assert_one_line_error(result, "missing not found")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.yaml"]  # no workspace, no logs/rdc.log


def test_check_of_a_missing_input_prints_no_estimate(tmp_path):
    config = tmp_path / "scene.yaml"
    config.write_text("input: missing\nworkspace: workspace\noutput: output\ncrs: EPSG:2154\n")
    result = rdc("check", "--config", str(config))
    assert_one_line_error(result, "input:", "missing not found")
    assert "estimate" not in result.stdout + result.stderr and not result.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.yaml"]


def test_status_of_a_fresh_workspace(scene):
    result = rdc("status", "--config", str(scene))
    assert result.returncode == 0
    lines = result.stdout.splitlines()
    assert len(lines) == 14 and all(line.split()[1] == "pending" for line in lines)
    assert not (Path(scene).parent / "workspace").exists()  # status writes nothing either


def test_a_partial_read_digest_is_imported_from_where_it_is_defined(tmp_path):
    """sfm's partial read of videos/ (sampled_videos_digest, re-exported by rdc.io.metadata): the status
    of a done workspace computes it without importing pandas or scipy."""
    assert heavy_modules_loaded_by("from rdc.steps.catalog import light_steps\n"
                                   "sfm = next(s for s in light_steps() if s.name == 'sfm')\n"
                                   f"sfm.partial_reads[0][1]({str(tmp_path)!r})") == []


def header_only_scan(input_folder: Path, points: int) -> None:
    """input/Lidar/scan.ply with a PLY header of `points` points and no data (rdc check reads headers only)."""
    (input_folder / "Lidar").mkdir(parents=True)
    (input_folder / "Lidar" / "scan.ply").write_text(
        f"ply\nformat binary_little_endian 1.0\nelement vertex {points}\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n")


def test_check_names_the_step_whose_memory_the_machine_lacks(tmp_path):
    """A scan too large for this machine's memory (a PLY header of 200M points: rdc check reads headers
    only): the peak is a step that holds the whole cloud, not the mesh, which its budget bounds; the
    warning names that step and what to do."""
    from rdc.preflight import memory_bytes

    header_only_scan(tmp_path / "input", 200_000_000)
    config = tmp_path / "scene.yaml"
    config.write_text("input: input\n")
    result = rdc("check", "--config", str(config))
    errors = [line for line in result.stdout.splitlines() if line.startswith("error:")]
    # a disk with less than the 12 GB this scan's run would need free makes its one error: not this test's
    assert result.returncode == 0 or (result.returncode == 2 and len(errors) == 1 and "GB free" in errors[0]), \
        result.stdout + result.stderr
    peak = next(line for line in result.stdout.splitlines() if line.strip().startswith("memory:"))
    assert "(register_lidar;" in peak  # 232 bytes a point beside the mesh's 8 GB tile budget
    if memory_bytes()[1] < 30e9:
        warning = next(line for line in result.stdout.splitlines() if "may need" in line)
        assert warning.startswith("warning: register_lidar may need") and "prepare_lidar.voxel_size_m" in warning


def test_run_needs_the_disk_of_the_steps_it_runs(tmp_path, monkeypatch):
    """`rdc run --until sfm` on a disk that cannot hold the whole run (its depth maps and export) but
    holds the scan's and the photos' copies is not refused; the whole run is, naming its largest steps;
    a render_depth stopped part way needs only what its resume folder lacks."""
    from PIL import Image

    from rdc import preflight
    from rdc.config import load_config
    from rdc.pipeline import Pipeline

    header_only_scan(tmp_path / "input", 100_000)
    (tmp_path / "input" / "Pictures" / "site").mkdir(parents=True)
    for k in range(6):
        Image.new("RGB", (2000, 1500), (90, 120, 150)).save(tmp_path / "input" / "Pictures" / "site" / f"{k}.jpg")
    config_path = tmp_path / "scene.yaml"
    config_path.write_text("input: input\nworkspace: workspace\noutput: output\n")
    config = load_config(config_path)
    per_step = preflight.preflight(config).estimate["steps_disk_gb"]
    assert per_step["render_depth"] > 0.1 and per_step["export"] > 0.07  # 7.7 and 4.4 bytes a pixel
    before_sfm = per_step["prepare_lidar"] + per_step["prepare_pictures"]
    monkeypatch.setattr(preflight, "free_disk_bytes", lambda folder: (before_sfm + 0.01) * 1e9)
    pipeline = Pipeline(config)
    until_sfm = pipeline.to_run(until="sfm")
    assert until_sfm[0] == "prepare_lidar" and until_sfm[-1] == "sfm"
    assert preflight.preflight(config, quiet=True, steps=until_sfm).errors == []
    with pytest.raises(UserError) as refused:
        preflight.preflight(config, quiet=True, steps=pipeline.to_run())
    message = str(refused.value)
    assert "\n" not in message and "(render_depth 0.1, export 0.1)" in message and "workspace has 0.0 GB free" in message
    assert preflight.preflight(config).errors  # rdc check: the whole run
    resume = tmp_path / "workspace" / ".resume" / "render_depth"
    resume.mkdir(parents=True)
    (resume / "frames.npz").write_bytes(b"\1" * int((per_step["render_depth"] - before_sfm) * 1e9 + 20e6))
    assert preflight.preflight(config, quiet=True, steps=["render_depth"]).errors == []


def test_check_counts_what_a_resumed_run_has_written(tmp_path, monkeypatch):
    """A run that stopped part way needs only the rest of its disk: rdc check (and rdc run's own
    check) subtract what the workspace and the output already hold from the estimate."""
    from rdc import preflight
    from rdc.config import load_config

    header_only_scan(tmp_path / "input", 1_000_000)
    config = tmp_path / "scene.yaml"
    config.write_text("input: input\nworkspace: workspace\noutput: output\n")
    needed = preflight.preflight(load_config(config)).estimate["disk_gb"] * 1e9  # 60 bytes a point
    monkeypatch.setattr(preflight, "free_disk_bytes", lambda folder: needed - 50e6)
    first = preflight.preflight(load_config(config))
    assert len(first.errors) == 1 and "GB more" in first.errors[0] and "workspace has 0 GB free" in first.errors[0]
    (tmp_path / "workspace").mkdir()
    (tmp_path / "workspace" / "cloud.ply").write_bytes(b"\1" * 55_000_000)
    resumed = preflight.preflight(load_config(config))
    assert resumed.errors == [] and "GB of it already written" in str(resumed)
