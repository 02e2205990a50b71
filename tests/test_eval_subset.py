"""eval_subset's lists in the dataset folder: replaced all together once the step completes, never half.

A hand-made exported sequence (a camera moving 0.5 m forward per frame) is enough for the step: no
pipeline runs before it."""

import errno
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdc.config import SCHEMA
from rdc.pipeline import Pipeline
from rdc.steps import eval_subset

FRAMES = 8


def _exported_scene(root: Path, max_frames: int) -> dict:
    """A workspace whose export lists one video sequence of FRAMES frames, all with ground truth."""
    output, workspace = root / "output", root / "workspace"
    sequence = output / "walk"
    sequence.mkdir(parents=True)
    names = [f"{i:06d}" for i in range(FRAMES)]
    pd.DataFrame({"name": names}).to_csv(sequence / "metadata.csv", index=False)
    first_from_cam = np.zeros((FRAMES, 3, 4))
    first_from_cam[:, :, :3] = np.eye(3)
    first_from_cam[:, 2, 3] = 0.5 * np.arange(FRAMES)  # forward (camera z), 0.5 m a frame
    np.savetxt(sequence / "poses.txt", first_from_cam.reshape(FRAMES, 12))
    np.savetxt(sequence / "intrinsics.txt", [[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    (sequence / "interpolated.txt").write_text("")
    for name in names:
        np.save(sequence / f"{name}.npy", np.ones((96, 128), np.float32))
    (workspace / "export").mkdir(parents=True)
    (workspace / "export" / "exported.txt").write_text(f"walk {FRAMES}\n")
    section = {key: option.default for key, option in SCHEMA["eval_subset"].items()}
    return {"input": str(root / "input"), "workspace": str(workspace), "output": str(output),
            "eval_subset": dict(section, max_frames=max_frames)}


def _run(config: dict) -> None:
    Pipeline(config, steps=[eval_subset.STEP]).run_step(eval_subset.STEP)


def test_a_failure_while_writing_the_lists_leaves_the_previous_ones(tmp_path, monkeypatch):
    """Before: test_files.txt was copied into the dataset, then fpv.txt; a full disk between the two
    left a new test_files.txt beside the previous fpv.txt (and a step not done)."""
    config = _exported_scene(tmp_path, max_frames=0)
    _run(config)
    output = Path(config["output"])
    previous = {name: (output / name).read_bytes() for name in ("test_files.txt", "fpv.txt")}
    # The last frame has no next pose: 7 frames listed, each moving straight ahead (FPV at the centre).
    assert previous["test_files.txt"].decode().split() == [f"walk/{i:06d}.jpg" for i in range(FRAMES - 1)]
    assert previous["fpv.txt"].decode().splitlines()[0] == "walk/000000.jpg 64.000 48.000"
    manifest = (Path(config["workspace"]) / ".rdc" / "eval_subset.json").read_bytes()

    real_copyfile = shutil.copyfile

    def disk_full_at_fpv(source, target, *args, **kwargs):
        if Path(target).name == "fpv.txt" and Path(target).parent != Path(config["workspace"]) / "eval_subset":
            raise OSError(errno.ENOSPC, "No space left on device", str(target))
        return real_copyfile(source, target, *args, **kwargs)

    rerun = dict(config, eval_subset=dict(config["eval_subset"], max_frames=3))  # other lists
    monkeypatch.setattr(shutil, "copyfile", disk_full_at_fpv)
    with pytest.raises(OSError, match="No space left"):
        _run(rerun)
    monkeypatch.undo()
    assert {name: (output / name).read_bytes() for name in previous} == previous
    assert sorted(p.name for p in output.iterdir()) == ["fpv.txt", "test_files.txt", "walk"]  # no stage left
    assert (Path(config["workspace"]) / ".rdc" / "eval_subset.json").read_bytes() == manifest
    assert (Path(config["workspace"]) / "eval_subset" / "test_files.txt").read_bytes() == previous["test_files.txt"]

    _run(rerun)  # the disk freed: both lists replaced together
    listed = (output / "test_files.txt").read_text().split()
    assert len(listed) == 3 and set(listed) < set(previous["test_files.txt"].decode().split())
    assert [line.split()[0] for line in (output / "fpv.txt").read_text().splitlines()] == listed
