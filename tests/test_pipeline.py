import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rdc.errors import UserError
from rdc.pipeline import Pipeline
from rdc.step import Step
from toy_steps import TOY_STEPS, toy_config


@pytest.fixture
def root(tmp_path):
    (tmp_path / "input").mkdir()
    (tmp_path / "input" / "numbers.txt").write_text("1 2 3\n")
    return tmp_path


def _states(pipeline):
    return {s.step.name: (s.state, s.reason) for s in pipeline.states()}


def test_fresh_run_then_everything_done(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    assert {s for s, _ in _states(pipeline).values()} == {"pending"}
    assert pipeline.run() == ["count", "double", "report"]
    assert (root / "ws" / "report.txt").read_text() == "value=6\n"
    assert {s for s, _ in _states(pipeline).values()} == {"done"}
    assert pipeline.run() == []


def test_manifest_records_config_inputs_outputs_and_versions(root):
    Pipeline(toy_config(root), TOY_STEPS).run()
    manifest = json.loads((root / "ws" / ".rdc" / "count.json").read_text())
    assert manifest["config"] == {"toy": {"factor": 1}}
    assert set(manifest["inputs"]) == {"input:numbers.txt"}
    assert manifest["outputs"] == ["count.txt"]
    assert manifest["report"] == {"numbers": 3}
    assert "numpy" in manifest["versions"] and manifest["wall_s"] >= 0
    double = json.loads((root / "ws" / ".rdc" / "double.json").read_text())
    assert double["upstream"] == {"count": manifest["run_id"]}


def test_an_option_added_by_a_newer_rdc_at_its_default_keeps_a_finished_step_done(root):
    """An upgrade adds `register_lidar.image_pooled_renders` (default 1) to a section a finished run
    recorded without it: the step is not rerun (hours at the paper's scale) while the option holds its
    default, is once the user sets it, and an option the code no longer has is ignored."""
    from rdc.config import section_hash, validate

    step = Step("count", "count the input numbers", TOY_STEPS[0].run, config_keys=("toy", "register_lidar"),
                inputs=("numbers.txt",), writes=("count.txt",))
    config = {**toy_config(root), "register_lidar": validate({}, root)["register_lidar"]}
    Pipeline(config, [step]).run()
    path = root / "ws" / ".rdc" / "count.json"
    manifest = json.loads(path.read_text())
    older = {**config, "register_lidar": {k: v for k, v in config["register_lidar"].items()
                                          if k != "image_pooled_renders"}}
    manifest["config"]["register_lidar"] = {**older["register_lidar"], "an_option_since_removed": 3}
    manifest["config_hash"] = section_hash(older, step.config_keys)
    path.write_text(json.dumps(manifest))
    assert manifest["config_hash"] != section_hash(config, step.config_keys)
    assert _states(Pipeline(config, [step]))["count"] == ("done", "")
    assert Pipeline(config, [step]).run() == []

    config["register_lidar"]["image_pooled_renders"] = 8
    assert _states(Pipeline(config, [step]))["count"] == (
        "stale", "config changed: register_lidar.image_pooled_renders")
    config["register_lidar"]["image_pooled_renders"] = 1
    config["toy"]["factor"] = 2
    assert _states(Pipeline(config, [step]))["count"] == ("stale", "config changed: toy.factor")


def test_config_change_makes_the_step_and_downstream_stale(root):
    Pipeline(toy_config(root), TOY_STEPS).run()
    config = toy_config(root)
    config["toy"]["factor"] = 10
    pipeline = Pipeline(config, TOY_STEPS)
    states = _states(pipeline)
    assert states["count"] == ("stale", "config changed: toy.factor")
    assert states["double"] == ("stale", "upstream count is stale")
    assert pipeline.run() == ["count", "double", "report"]
    assert (root / "ws" / "report.txt").read_text() == "value=60\n"


def test_replaced_input_artifact_makes_downstream_stale(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    pipeline.run()
    (root / "ws" / "count.txt").write_text("100")  # a manual fix of an intermediate result
    states = _states(pipeline)
    assert states["count"][0] == "done"
    assert states["double"] == ("stale", "input count.txt changed")
    assert states["report"] == ("stale", "upstream double is stale")
    assert pipeline.run() == ["double", "report"]
    assert (root / "ws" / "report.txt").read_text() == "value=200\n"


def test_changed_user_input_makes_the_first_step_stale(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    pipeline.run()
    (root / "input" / "numbers.txt").write_text("1 2 3 4\n")
    assert _states(pipeline)["count"] == ("stale", "input input:numbers.txt changed")


def test_only_reruns_one_step_and_downstream_becomes_stale(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    pipeline.run()
    assert pipeline.run(only="double") == ["double"]
    states = _states(pipeline)
    assert states["count"][0] == "done" and states["double"][0] == "done"
    assert states["report"] == ("stale", "upstream double reran")


def test_from_until_force_and_unknown_step(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    assert pipeline.run(until="count") == ["count"]
    assert pipeline.run(start="double", until="double") == ["double"]
    assert pipeline.run(force=True, start="count") == ["count", "double", "report"]
    with pytest.raises(UserError, match="unknown step 'nope'"):
        pipeline.run(only="nope")


def test_only_with_pending_upstream_is_a_clear_error(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    with pytest.raises(UserError, match="double needs count, which has not run"):
        pipeline.run(only="double")


def test_deleted_output_makes_the_step_stale(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    pipeline.run()
    (root / "ws" / "report.txt").unlink()
    assert _states(pipeline)["report"] == ("stale", "output report.txt missing")


def test_resume_after_a_step_killed_midway(root):
    """kill -9 inside `double`: no manifest and no output for it; the next run resumes there."""
    env = dict(os.environ, RDC_TOY_KILL="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    result = subprocess.run([sys.executable, str(Path(__file__).parent / "toy_steps.py"), str(root)], env=env)
    assert result.returncode == -9
    ws = root / "ws"
    assert (ws / ".rdc" / "count.json").is_file()
    assert not (ws / ".rdc" / "double.json").exists()
    assert not (ws / "double").exists()  # the half-written folder never took the final name
    assert (ws / ".tmp-double" / "partial.txt").exists()
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    states = _states(pipeline)
    assert states["count"][0] == "done" and states["double"][0] == "pending"
    assert pipeline.run() == ["double", "report"]
    assert not (ws / ".tmp-double").exists()
    assert sorted(p.name for p in (ws / "double").iterdir()) == ["value.txt"]
    assert (ws / "report.txt").read_text() == "value=6\n"


def test_failing_step_keeps_its_previous_manifest_and_leaves_no_temporary_output(root):
    pipeline = Pipeline(toy_config(root), TOY_STEPS)
    pipeline.run()
    manifest = (root / "ws" / ".rdc" / "double.json").read_text()
    (root / "ws" / "count.txt").write_text("not a number")
    with pytest.raises(ValueError):
        pipeline.run()
    assert (root / "ws" / ".rdc" / "double.json").read_text() == manifest
    assert not (root / "ws" / ".tmp-double").exists()
    assert _states(pipeline)["double"][0] == "stale"  # the previous done state stays until a rerun commits


def test_an_optional_read_makes_a_dependency_only_when_its_option_is_on(root):
    """occlusion_mesh reads the videos' trajectories only with video_frames > 0: the engine's
    optional_reads. Off, a rerun of that producer leaves the step done; on, it makes it stale."""
    from rdc.step import Step

    def _summary(ctx):
        extra = ctx.read("extra.txt").read_text() if ctx.config["toy"].get("with_extra") else ""
        ctx.output("summary.txt").write_text((ctx.read("double") / "value.txt").read_text() + extra)

    extra = Step("extra", "an artifact of its own", lambda ctx: ctx.output("extra.txt").write_text("7"),
                 writes=("extra.txt",))
    summary = Step("summary", "double, and the extra when asked", _summary, config_keys=("toy",),
                   reads=("double",), writes=("summary.txt",), optional_reads=(("extra.txt", "toy.with_extra"),))
    for with_extra, expected in ((False, "done"), (True, "stale")):
        config = {**toy_config(root), "toy": {"factor": 1, "with_extra": with_extra}}
        pipeline = Pipeline(config, [*TOY_STEPS[:2], extra, summary])
        pipeline.run()
        pipeline.run(only="extra", force=True)
        assert _states(pipeline)["summary"][0] == expected, _states(pipeline)["summary"]


def _resident_gb() -> float:
    """This process and its children, as the step's peak counts them (measured here, not by rdc)."""
    import psutil

    me = psutil.Process()
    total = me.memory_info().rss
    for child in me.children(recursive=True):
        try:
            total += child.memory_info().rss
        except psutil.Error:
            pass
    return total / 1e9


def _hungry(ctx):
    import time

    import numpy as np

    ctx.output("hungry.txt").write_text(f"{_resident_gb()}")  # before the 400 MB
    block = np.ones(400_000_000 // 8)  # 400 MB, touched
    time.sleep(1.2)
    del block


def _light(ctx):
    ctx.output("light.txt").write_text(f"{_resident_gb()}")


def test_each_step_records_its_own_peak_memory(root):
    """The manifest's peak_rss_gb is the step's own (sampled while it runs), not the process's
    maximum so far: a step holding 400 MB for 1.2 s shows it above what the process held when it
    began, the tiny step after it no more than what the process holds when it begins (in a long
    test session the 400 MB freed may still be resident then, and then they are that step's too).
    The run is a fresh process: in a long test worker, memory freed by earlier tests stays resident
    (an allocator that keeps it) and the 400 MB may not raise the resident size at all (seen twice
    in whole suites: start and peak 2.054 and 2.091 GB)."""
    script = ("import sys; from pathlib import Path; from rdc.pipeline import Pipeline; from rdc.step import Step; "
              "from test_pipeline import _hungry, _light; from toy_steps import toy_config; "
              "steps = [Step('hungry', 'holds 400 MB', _hungry, writes=('hungry.txt',)), "
              "Step('light', 'reads a file', _light, reads=('hungry.txt',), writes=('light.txt',))]; "
              "Pipeline(toy_config(Path(sys.argv[1])), steps).run()")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    subprocess.run([sys.executable, "-c", script, str(root)], check=True, env=env, capture_output=True)
    hungry, light = (json.loads((root / "ws" / ".rdc" / f"{name}.json").read_text())["peak_rss_gb"]
                     for name in ("hungry", "light"))
    hungry_start, light_start = (float((root / "ws" / f"{name}.txt").read_text()) for name in ("hungry", "light"))
    assert hungry - hungry_start > 0.35, (hungry_start, hungry, light_start, light)
    assert light - light_start < 0.1, (hungry_start, hungry, light_start, light)
