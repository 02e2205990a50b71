"""The executor seam: local (in process or forked workers) and Dask (a LocalCluster of 2 processes)
run the same units to the same results, and a pipeline step run on Dask writes byte-identical files."""

from __future__ import annotations

import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from rdc.executor import DaskExecutor, LocalExecutor, Setup, executor_option
from rdc.errors import UserError

distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed (pip install -e '.[test]')")


def _table(size: int):
    return np.arange(size, dtype=np.int64) ** 2


def _lookup(state, unit):
    table = state
    return unit, int(table[unit]), os.getpid()


def _die_once(state, unit):
    """Kills its worker process the first time it runs (a lost worker), then answers."""
    marker = Path(unit)
    if not marker.exists():
        marker.write_text("died")
        os._exit(1)
    return marker.read_text()


def _timed(state, unit):
    """Sleeps a little: (unit, start, end), to see how many units ran at once."""
    import time

    start = time.monotonic()
    time.sleep(0.3)
    return unit, start, time.monotonic()


def _most_at_once(intervals) -> int:
    events = sorted([(start, 1) for _, start, _ in intervals] + [(end, -1) for _, _, end in intervals],
                    key=lambda e: (e[0], e[1]))
    running = most = 0
    for _, change in events:
        running += change
        most = max(most, running)
    return most


@pytest.fixture(scope="module")
def dask_executor():
    executor = DaskExecutor(workers=2)
    yield executor
    executor.close()


def test_local_executors_give_what_a_loop_gives():
    units = list(range(40))
    expected = {u: u * u for u in units}
    serial = LocalExecutor().map(_lookup, units, Setup(_table, (100,)), workers=1)
    assert {u: v for u, v, _ in serial} == expected
    forked = list(LocalExecutor().map(_lookup, units, Setup(_table, (100,)), workers=2))
    assert {u: v for u, v, _ in forked} == expected
    assert len({pid for _, _, pid in forked} - {os.getpid()}) >= 1  # the work left this process
    ordered = [u for u, _, _ in LocalExecutor().map(_lookup, units, Setup(_table, (100,)), workers=2, ordered=True)]
    assert ordered == units


def test_dask_runs_units_with_a_scattered_setup(dask_executor):
    units = list(range(60))
    results = list(dask_executor.map(_lookup, units, Setup(_table, (100,))))
    assert sorted((u, v) for u, v, _ in results) == [(u, u * u) for u in units]
    worker_pids = {pid for _, _, pid in results}
    assert os.getpid() not in worker_pids and len(worker_pids) == 2  # both processes took units
    ordered = [u for u, _, _ in dask_executor.map(_lookup, units, Setup(_table, (100,)), ordered=True)]
    assert ordered == units


def test_at_once_bounds_the_units_running_together(dask_executor):
    """Units that each take a memory budget (the mesh's tiles): at most `at_once` run together, on
    either executor, ordered or not; without it both Dask workers are busy at once."""
    units = list(range(6))
    for ordered in (True, False):
        one_by_one = list(dask_executor.map(_timed, units, at_once=1, ordered=ordered))
        assert sorted(u for u, _, _ in one_by_one) == units and _most_at_once(one_by_one) == 1
    assert [u for u, _, _ in dask_executor.map(_timed, units, at_once=1, ordered=True)] == units
    assert _most_at_once(list(dask_executor.map(_timed, units))) == 2
    forked = list(LocalExecutor(workers=2).map(_timed, units, at_once=1))
    assert sorted(u for u, _, _ in forked) == units and _most_at_once(forked) == 1


def test_dask_retries_the_task_of_a_lost_worker(dask_executor, tmp_path):
    units = [str(tmp_path / f"unit{i}") for i in range(3)]
    assert sorted(dask_executor.map(_die_once, units)) == ["died"] * 3


def _die(state, unit):
    os._exit(1)


def test_a_unit_whose_workers_keep_dying_is_one_line():
    executor = DaskExecutor(workers=1)
    try:
        with pytest.raises(UserError, match=r"workers running a unit of _die died 4 times.*--memory-limit"):
            list(executor.map(_die, [0]))
    finally:
        executor.close()


def test_a_local_worker_that_dies_is_one_line_not_a_wait():
    """A forked worker lost (out of memory, killed, a native library's abort) stops the map with one
    line naming the work; multiprocessing.Pool, used before, waited for its unit forever."""
    outcome = {}

    def consume():
        try:
            list(LocalExecutor().map(_die, range(4), workers=2))
        except UserError as error:
            outcome["error"] = str(error)

    thread = threading.Thread(target=consume, daemon=True)
    thread.start()
    thread.join(120)
    assert not thread.is_alive(), "the map still waits for the lost unit"
    assert "a worker process died in _die" in outcome["error"] and "\n" not in outcome["error"]


def test_executor_flag_and_config_errors():
    assert executor_option("local") == {"kind": "local"}
    assert executor_option("tcp://10.0.0.2:8786") == {"kind": "dask", "address": "tcp://10.0.0.2:8786"}
    with pytest.raises(UserError, match="--executor"):
        executor_option("cluster")
    with pytest.raises(UserError, match="no Dask scheduler answers at tcp://127.0.0.1:1"):
        DaskExecutor("tcp://127.0.0.1:1")


def test_eval_on_dask_scores_like_the_formula(dask_executor, tmp_path):
    """rdc eval's chunks of frames scored on the cluster: the mean absolute error of a constant
    prediction, as computed by hand, over 40 frames in 3 sequences."""
    from rdc.eval.report import evaluate

    rng = np.random.default_rng(4)
    dataset, pred = tmp_path / "dataset", tmp_path / "pred"
    truths = []
    for k in range(40):
        sequence = f"seq{k % 3}"
        for root in (dataset, pred):
            (root / sequence).mkdir(parents=True, exist_ok=True)
        gt = rng.uniform(2, 30, (24, 32)).astype(np.float32)
        gt[rng.random(gt.shape) < 0.3] = np.inf
        np.save(dataset / sequence / f"{k:06d}.npy", gt)
        np.save(pred / sequence / f"{k:06d}.npy", np.full(gt.shape, 12.0, np.float32))
        truths.append(gt[np.isfinite(gt)])
    on_dask = evaluate(dataset, {"constant": pred}, tmp_path / "dask", workers=2, executor=dask_executor)
    local = evaluate(dataset, {"constant": pred}, tmp_path / "local", workers=1)
    expected = np.mean(np.abs(12.0 - np.concatenate(truths)))
    assert on_dask["constant"]["MAE"] == pytest.approx(expected, rel=1e-9)
    assert on_dask["constant"]["frames"] == 40
    assert local["constant"]["MAE"] == pytest.approx(on_dask["constant"]["MAE"], rel=1e-12)


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_steps_on_a_local_cluster_are_byte_identical(synth_small_rendered, tmp_path):
    """The small scene's localization, depth maps, flow and dataset made again by a LocalCluster of 2
    processes: every file the same, byte for byte, as the local run's."""
    from rdc.config import load_config
    from rdc.pipeline import Pipeline

    Pipeline(synth_small_rendered).run(until="export")
    workspace, output = Path(synth_small_rendered["workspace"]), Path(synth_small_rendered["output"])
    copy = tmp_path / "workspace"
    shutil.copytree(workspace, copy, copy_function=os.link,
                    ignore=shutil.ignore_patterns("localized", "depth", "flow", ".resume"))
    config_path = tmp_path / "scene.yaml"
    user = yaml.safe_load(Path(synth_small_rendered["_config_path"]).read_text())
    user.update(input=synth_small_rendered["input"], workspace=str(copy), output=str(tmp_path / "output"),
                executor={"kind": "dask", "workers": 2})
    config_path.write_text(yaml.safe_dump(user))
    pipeline = Pipeline(load_config(config_path))
    try:
        for step in ("localize_videos", "render_depth", "render_flow", "export"):
            assert pipeline.run(only=step) == [step]
        assert pipeline.executor.kind == "dask"
    finally:
        pipeline.close()
    for artifact in ("localized", "depth", "flow"):
        _assert_same_files(workspace / artifact, copy / artifact)
    # eval_subset's lists, written into the output by a later step other tests may have run
    _assert_same_files(output, tmp_path / "output", leave_out={"test_files.txt", "fpv.txt"})


def _assert_same_files(local_root: Path, dask_root: Path, leave_out: set = frozenset()) -> None:
    local, on_dask = (_tree(root) for root in (local_root, dask_root))
    local = {name: data for name, data in local.items() if name not in leave_out}
    assert sorted(local) == sorted(on_dask) and len(local) > 10, local_root.name
    different = [name for name in local if local[name] != on_dask[name]]
    assert different == [], local_root.name


def _workspace_without(scene: dict, artifact: str, tmp_path: Path) -> tuple[Path, Path, dict]:
    """The session's workspace (hard links) without `artifact` and resume data, and its config."""
    copy = tmp_path / "workspace"
    shutil.copytree(scene["workspace"], copy, copy_function=os.link, ignore=shutil.ignore_patterns(artifact, ".resume"))
    user = yaml.safe_load(Path(scene["_config_path"]).read_text())
    user.update(input=scene["input"], workspace=str(copy), output=str(tmp_path / "output"))
    config_path = tmp_path / "scene.yaml"
    config_path.write_text(yaml.safe_dump(user))
    return copy, config_path, user


@pytest.mark.slow  # 30 s beyond the shared pipeline: the quick suite's budget
def test_a_killed_render_resumes_on_dask_to_the_same_files(synth_small_rendered, tmp_path):
    """kill -9 a local render_depth once it has written some frames; the rerun, on a LocalCluster,
    renders only the frames not written and gives the uninterrupted run's files, byte for byte."""
    import signal
    import subprocess
    import sys
    import time

    workspace = Path(synth_small_rendered["workspace"])
    copy, config_path, user = _workspace_without(synth_small_rendered, "depth", tmp_path)
    run = subprocess.Popen([sys.executable, "-m", "rdc.cli", "run", "--config", str(config_path), "--only",
                            "render_depth", "--no-check"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    scratch = copy / ".resume" / "render_depth"
    deadline = time.time() + 600
    while len(list(scratch.glob("*/[0-9I]*.npy"))) < 20 and run.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    run.send_signal(signal.SIGKILL)
    run.wait()
    written = len(list(scratch.glob("*/[0-9I]*.npy")))
    total = len(list((workspace / "depth").glob("*/[0-9I]*.npy")))
    assert 20 <= written < total, (written, total)
    assert not (copy / "depth").exists()  # nothing committed by the killed run

    user["executor"] = {"kind": "dask", "workers": 2}
    config_path.write_text(yaml.safe_dump(user))
    resumed = subprocess.run([sys.executable, "-m", "rdc.cli", "-v", "run", "--config", str(config_path), "--only",
                              "render_depth", "--no-check"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"{written} frames kept from an earlier run" in resumed.stdout + resumed.stderr
    local, on_dask = _tree(workspace / "depth"), _tree(copy / "depth")
    assert sorted(local) == sorted(on_dask)
    assert [name for name in local if local[name] != on_dask[name]] == []


@pytest.mark.slow  # localize_videos twice: 50 s
def test_a_killed_localization_resumes_at_the_chunks_not_done(synth_small_rendered, tmp_path):
    """kill -9 localize_videos once a chunk is done; the rerun keeps the done chunks, localizes the
    others and gives the uninterrupted run's localization, byte for byte."""
    import signal
    import subprocess
    import sys
    import time

    workspace = Path(synth_small_rendered["workspace"])
    copy, config_path, user = _workspace_without(synth_small_rendered, "localized", tmp_path)
    command = [sys.executable, "-m", "rdc.cli", "-v", "run", "--config", str(config_path), "--only",
               "localize_videos", "--no-check"]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    scratch = copy / ".resume" / "localize_videos"
    deadline = time.time() + 600
    while not list(scratch.glob("*/chunk_*/rows.csv")) and run.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    run.send_signal(signal.SIGKILL)
    run.wait()
    done = len(list(scratch.glob("*/chunk_*/rows.csv")))
    assert done >= 1 and not (copy / "localized").exists(), done

    resumed = subprocess.run(command, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    kept = [int(n) for n in re.findall(r"(\d+) of \d+ chunks kept from an earlier run", resumed.stderr)]
    assert sum(kept) == done, resumed.stderr[-2000:]
    _assert_same_files(workspace / "localized", copy / "localized")


def test_run_with_a_scheduler_that_does_not_answer_is_one_line(tmp_path):
    import subprocess
    import sys

    (tmp_path / "input" / "Pictures" / "group").mkdir(parents=True)
    (tmp_path / "scene.yaml").write_text("input: input\nlidar: none\n")
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(tmp_path / "scene.yaml"),
                             "--executor", "tcp://127.0.0.1:1", "--no-check"], capture_output=True, text=True)
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if line.startswith("rdc: error")]
    assert len(errors) == 1 and "executor.address" in errors[0] and "tcp://127.0.0.1:1" in errors[0]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "workspace" / ".rdc").exists()  # no step ran


def test_the_cluster_example_config_runs_on_a_scheduler_address():
    """configs/cluster.yaml with its scheduler address replaced by a running LocalCluster's (what CI
    can start; a SLURM cluster's address from dask-jobqueue goes in the same place): the executor it
    makes runs the units on that cluster's worker processes and gives a loop's results."""
    from distributed import LocalCluster

    from rdc.config import load_config
    from rdc.executor import make_executor

    config = load_config(Path(__file__).resolve().parents[1] / "configs" / "cluster.yaml")
    assert config["executor"]["kind"] == "dask" and config["executor"]["address"].startswith("tcp://")
    assert config["occlusion_mesh"]["parallel_tiles"] > 1
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        executor = make_executor({**config["executor"], "address": cluster.scheduler_address})
        try:
            results = sorted(executor.map(_lookup, range(6), Setup(_table, (10,))))
        finally:
            executor.close()
    assert [result[:2] for result in results] == [(unit, unit * unit) for unit in range(6)]
    assert os.getpid() not in {result[2] for result in results}
