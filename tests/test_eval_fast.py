"""`rdc eval`'s fixed cost (issue 27): workers only when the job and the idle CPUs call for them, plots
written without matplotlib; the figures the same to the last bit either way. Timings:
benchmarks/eval.py --fixed-cost."""

import json
import subprocess
import sys

import numpy as np
import pytest

from rdc.eval import engine
from rdc.eval.report import evaluate


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_fast")
    rng = np.random.default_rng(5)
    for i in range(6):
        gt = rng.uniform(1, 60, (30, 90)).astype(np.float32)
        gt[rng.uniform(size=gt.shape) < 0.6] = np.inf
        pred = np.where(np.isfinite(gt), gt, 20) * rng.uniform(0.8, 1.2, gt.shape)
        for name, depth in (("gt", gt), ("pred", pred.astype(np.float32))):
            (root / name / f"s{i % 2}").mkdir(parents=True, exist_ok=True)
            np.save(root / name / f"s{i % 2}" / f"{i:06d}.npy", depth)
    return root


def test_default_workers_follow_the_frames_and_the_idle_cpus(monkeypatch):
    monkeypatch.setattr(engine.os, "sched_getaffinity", lambda pid: set(range(4)), raising=False)
    monkeypatch.setattr(engine.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert engine.auto_workers(200) == 1  # under DEFAULT_FRAMES_PER_WORKER frames a worker
    assert engine.auto_workers(2500) == 2 and engine.auto_workers(50_000) == 4
    monkeypatch.setattr(engine.os, "getloadavg", lambda: (3.2, 3.0, 3.0))  # one CPU idle
    assert engine.auto_workers(50_000) == 1
    assert engine.auto_workers(200, requested=3) == 3  # asked for: as before, 16 frames a worker at least
    assert engine.auto_workers(20, requested=3) == 1


def test_no_plots_gives_the_same_figures_and_neither_imports_matplotlib(small_set, tmp_path):
    with_plots = evaluate(small_set / "gt", {"p": small_set / "pred"}, tmp_path / "a", workers=1)
    for out, plots in (("b", False), ("c", True)):  # the plots are SVG written by rdc.eval.svg
        code = ("import json, sys\nfrom pathlib import Path\nfrom rdc.eval.report import evaluate\n"
                f"s = evaluate(Path({str(small_set / 'gt')!r}), {{'p': Path({str(small_set / 'pred')!r})}}, "
                f"Path({str(tmp_path / out)!r}), workers=1, draw_plots={plots})\n"
                "print(json.dumps({'matplotlib': 'matplotlib' in sys.modules}))")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr
        assert json.loads(result.stdout.splitlines()[-1]) == {"matplotlib": False}
    plots = [sorted(p.name for p in (tmp_path / out).glob("*.svg")) for out in ("a", "c")]
    assert plots[0] == plots[1] and len(plots[0]) >= 4
    same = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert same["predictors"] == json.loads((tmp_path / "a" / "summary.json").read_text())["predictors"]
    assert with_plots["p"]["frames"] == 6 and list((tmp_path / "a").glob("*.svg"))
    assert not list((tmp_path / "b").glob("*.svg")) and not list((tmp_path / "b").glob("*.csv"))
    assert "Not drawn (`rdc eval --no-plots`)." in (tmp_path / "b" / "summary.md").read_text()
