"""Reproducible runs: the same input and config give byte-identical outputs.

Two clean runs of the small synthetic scene, in the same folder (paths are part of some files: a video's
source.txt, the photos' links), every file of the workspace and of the dataset compared byte for byte.
Left out: what records the run rather than its result (the manifests' run ids and times, the log, the
HTML report that shows them, the units' cache keys, the timings in reports); an SQLite database is
compared by its rows, a JSON report's numbers to 12 significant digits (see _report_values).
"""

import hashlib
import json
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

NOT_RESULTS = (".rdc/", "logs/", "report.html")
CACHE_KEYS = ".unit_key"  # digests of what a unit was made from, file times included: bookkeeping


def _report_values(value):
    """A report's content without its timings (keys ending in _s: seconds this run took), its numbers to
    12 significant digits: open3d's ICP sums its residuals over threads, so the rmse it reports varies in
    the last bit (the registration itself, and all after it, are identical)."""
    if isinstance(value, dict):
        return {k: _report_values(v) for k, v in value.items() if not k.endswith("_s")}
    if isinstance(value, list):
        return [_report_values(v) for v in value]
    return float(f"{value:.12g}") if isinstance(value, float) else value


def _content(path: Path) -> bytes:
    """What to compare of a file: its bytes; a JSON report without timings; an SQLite database's rows
    (its pages follow the order in which threads inserted them)."""
    if path.suffix == ".json":
        return json.dumps(_report_values(json.loads(path.read_text())), sort_keys=True).encode()
    if path.suffix == ".db":
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            tables = [name for (name,) in db.execute("select name from sqlite_master where type='table' order by name")]
            return repr({t: sorted(map(repr, db.execute(f"select * from {t}"))) for t in tables}).encode()
    return path.read_bytes()


def _files(root: Path) -> dict[str, str]:
    """{relative name: content digest} of every result file under `root`."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_file() and not rel.startswith(NOT_RESULTS) and path.name != CACHE_KEYS:
            out[rel] = hashlib.sha256(_content(path)).hexdigest()
    return out


def _run(scene: Path) -> float:
    started = time.time()
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(scene / "scene.yaml")],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    return time.time() - started


def test_sift_on_every_core_writes_the_rows_of_one_thread(synth_small, tmp_path):
    """The SfM's extraction (rdc.io.colmap.extract_in_order) on two threads: its database row for row
    that of a one-thread extraction (COLMAP's threads alone write the images in finishing order)."""
    from rdc.io.colmap import CameraGroup, extract_camera_group, extract_in_order, extraction_options

    root = synth_small / "input" / "Pictures"
    names = [p.relative_to(root).as_posix() for p in sorted(root.rglob("*.jpg"))][:8]
    groups = [CameraGroup(names[:5], {"model": "OPENCV"}),
              CameraGroup(names[5:], {"model": "SIMPLE_RADIAL"}, peak_threshold=0.002)]
    one_thread = tmp_path / "one.db"
    for group in groups:
        extract_camera_group(one_thread, root, group.names, group.camera,
                             extraction_options(1600, 8192, group.peak_threshold))
    two_threads = tmp_path / "two.db"
    extract_in_order(two_threads, root, groups, 1600, 8192, num_threads=2)
    assert _content(two_threads) == _content(one_thread)
    with sqlite3.connect(two_threads) as db:
        assert [n for (n,) in db.execute("select name from images order by image_id")] == names
        assert db.execute("select count(*) from cameras").fetchone() == (2,)
        assert db.execute("select min(rows) from keypoints").fetchone()[0] > 500


def test_the_probes_features_seed_the_extraction_with_the_same_rows(synth_small, tmp_path):
    """The weak-texture probes' SIFT (rdc.io.colmap.choose_peak_threshold) written into the SfM's
    database before the extraction, which skips those images: the database row for row that of an
    extraction of every image."""
    from rdc.io.colmap import (CameraGroup, choose_peak_threshold, extract_in_order, extract_registered,
                               extraction_options, register_in_order, write_features)

    root = synth_small / "input" / "Pictures"
    names = [p.relative_to(root).as_posix() for p in sorted(root.rglob("*.jpg"))][:6]
    group = CameraGroup(names, {"model": "OPENCV"})
    features: dict = {}
    threshold, _ = choose_peak_threshold(root, names, group.camera, extraction_options(1600, 8192), 100, tmp_path,
                                         features=features)
    assert threshold == group.peak_threshold and len(features) == 3
    seeded = tmp_path / "seeded.db"
    register_in_order(seeded, root, [group], 8192)
    write_features(seeded, features)
    extract_registered(seeded, root, [group], 1600, 8192, num_threads=2)
    whole = tmp_path / "whole.db"
    extract_in_order(whole, root, [group], 1600, 8192, num_threads=2)
    assert _content(seeded) == _content(whole)


@pytest.mark.slow
def test_two_runs_give_byte_identical_outputs(synth_small, tmp_path, capsys):
    scene = tmp_path / "scene"
    shutil.copytree(synth_small / "input", scene / "input")
    shutil.copy(synth_small / "scene.yaml", scene / "scene.yaml")
    first_s = _run(scene)
    first = {"workspace": _files(scene / "workspace"), "output": _files(scene / "output")}
    shutil.rmtree(scene / "workspace")
    shutil.rmtree(scene / "output")
    second_s = _run(scene)
    second = {"workspace": _files(scene / "workspace"), "output": _files(scene / "output")}
    with capsys.disabled():
        print(f"\ntwo runs of the small scene: {first_s:.0f} s and {second_s:.0f} s, "
              f"{sum(len(f) for f in first.values())} files compared")
    differing = {folder: [name for name in first[folder] if first[folder][name] != second[folder].get(name)]
                 for folder in first}
    assert differing == {"workspace": [], "output": []}
    assert {f: sorted(first[f]) for f in first} == {f: sorted(second[f]) for f in second}
    assert len(first["output"]) > 100
