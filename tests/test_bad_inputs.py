"""Damaged inputs and misconfigurations, as a new user makes them: each is refused (or warned about) in
one line naming the file or the key, without a traceback, and leaves the input and the previous
outputs as they were.

One small scene (the session's synthetic scene, its scan thinned) is ingested once for the module;
each test breaks a copy of it. Most cases fail at the config check or in the ingest steps, in process
(`rdc.cli.main`); a few run the CLI in a subprocess (a file-size limit, another user).
"""

import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
import yaml

from rdc.cli import main
from rdc.pipeline import Pipeline

VIDEO_CSV = "input/Videos/flight_orbit_metadata.csv"
PHOTO = "input/Pictures/dslr/IMG_0003.jpg"


# --- the scene and its copies -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def template(synth_small, module_folder):
    """The session's small scene with a scan of 20k points, ingested (prepare_* done)."""
    root = module_folder / "bad_inputs"
    shutil.copytree(synth_small / "input", root / "input", ignore=shutil.ignore_patterns("*.las"))
    scan = laspy.read(synth_small / "input" / "Lidar" / "scan.las")
    scan.points = scan.points[np.arange(0, len(scan.points), 10)]  # every dimension kept (colours, times)
    scan.write(root / "input" / "Lidar" / "scan.las")
    shutil.copy(synth_small / "scene.yaml", root / "scene.yaml")
    assert main(["run", "--config", str(root / "scene.yaml"), "--until", "prepare_videos"]) == 0
    return root


@pytest.fixture
def scene(template, tmp_path):
    """A copy of the ingested scene to break; the test ends by checking what it must not have changed."""
    copy = tmp_path / "scene"
    shutil.copytree(template, copy, symlinks=True, ignore=shutil.ignore_patterns("logs"))
    return copy


def snapshot(folder: Path) -> dict:
    """Every file's bytes (a link's target; size, time and inode above 1 MB) under `folder`, the log and the
    run report left out."""
    out = {}
    for path in sorted(Path(folder).rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if rel.startswith("logs") or "/logs/" in rel or rel.endswith("report.html"):  # rewritten by every run
            continue
        if path.is_symlink():
            out[rel] = "-> " + os.readlink(path)
        elif path.is_file():
            stat = path.stat()  # a large file rewritten, even identically, gets another inode or time
            out[rel] = path.read_bytes() if stat.st_size < 1 << 20 else (stat.st_size, stat.st_mtime_ns, stat.st_ino)
    return out


def rdc(capsys, *args) -> tuple[int, str]:
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def assert_refused(code: int, err: str, *names: str, exit_code: int = 2) -> str:
    """The command failed with `exit_code`, its last line is `rdc: error: ...` naming every one of `names`."""
    assert "Traceback" not in err, err
    assert code == exit_code, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("rdc: error: "), err
    for name in names:
        assert name in line, line
    return line


def edit_config(scene: Path, **changes) -> Path:
    config = yaml.safe_load((scene / "scene.yaml").read_text())
    for dotted, value in changes.items():
        section = config
        *parents, key = dotted.split("__")
        for parent in parents:
            section = section.setdefault(parent, {})
        section[key] = value
    (scene / "scene.yaml").write_text(yaml.safe_dump(config))
    return scene / "scene.yaml"


def replace_file(path: Path, data: bytes | str) -> None:
    path.unlink()
    path.write_bytes(data.encode() if isinstance(data, str) else data)


def run_refused(capsys, scene: Path, *names: str, config: Path | None = None, until: str = "prepare_videos",
                exit_code: int = 2) -> str:
    """`rdc run` on the broken scene is refused naming `names`; the workspace (the previous outputs and
    the steps' done state) is byte for byte what it was."""
    before = snapshot(scene / "workspace")
    code, err = rdc(capsys, "run", "--config", config or scene / "scene.yaml", "--until", until)
    line = assert_refused(code, err, *names, exit_code=exit_code)
    assert snapshot(scene / "workspace") == before
    return line


def check_refused(capsys, config: Path, *names: str) -> str:
    code, err = rdc(capsys, "config", "--check", config)
    return assert_refused(code, err, *names)


def edit_csv(scene: Path, edit) -> None:
    import pandas as pd

    path = scene / VIDEO_CSV
    table = pd.read_csv(path, dtype=str)
    edited = edit(table)  # in place, or a new table
    table = edited if isinstance(edited, pd.DataFrame) else table
    path.unlink()
    table.to_csv(path, index=False)


# --- folders: never write inside the input ----------------------------------------------------------------
def test_output_inside_the_input_is_refused_before_anything(scene, capsys):
    """The export cleared output/<sequence>: with output: input/Pictures that was the user's photos."""
    photos = snapshot(scene / "input")
    config = edit_config(scene, output="input/Pictures")
    line = run_refused(capsys, scene, "output", "inside the input folder", config=config, until="export")
    assert str(scene / "input") in line
    assert snapshot(scene / "input") == photos


def test_workspace_inside_the_input_is_refused(scene, capsys):
    config = edit_config(scene, workspace="input/ws")
    check_refused(capsys, config, "workspace", "inside the input folder")
    assert not (scene / "input" / "ws").exists()


def test_output_holding_the_input_is_refused(scene, capsys):
    check_refused(capsys, edit_config(scene, output="."), "output", "holds the input folder")


def test_output_and_workspace_in_one_folder_are_refused(scene, capsys):
    check_refused(capsys, edit_config(scene, output="workspace"), "output", "also the workspace")


def test_output_that_is_a_file_is_refused(scene, capsys):
    (scene / "out.txt").write_text("not a folder")
    check_refused(capsys, edit_config(scene, output="out.txt/dataset"), "output", "is a file")


@pytest.mark.skipif(os.geteuid() != 0, reason="root can write anywhere: the test runs as another user")
def test_read_only_output_folder_is_refused(template, capsys):
    """A folder the user cannot write: one line at the start (before: a PermissionError's traceback)."""
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="rdc-readonly-"))
    try:
        os.chmod(root, 0o755)  # another user reads the scene; the output's folder is read-only
        (root / "input").mkdir()
        (root / "readonly").mkdir(mode=0o555)
        config = root / "scene.yaml"
        config.write_text(yaml.safe_dump({"input": "input", "workspace": "ws", "output": "readonly/dataset"}))
        os.seteuid(65534)
        try:
            code, err = rdc(capsys, "config", "--check", config)
        finally:
            os.seteuid(0)
        assert_refused(code, err, "output", "readonly", "not writable")
    finally:
        shutil.rmtree(root)


# --- the config ----------------------------------------------------------------------------------------
def test_nan_in_a_config_number(scene, capsys):
    """NaN passed every range check and reached scikit-learn's K-means as a traceback."""
    path = scene / "scene.yaml"
    path.write_text(path.read_text() + "  orientation_weight: .nan\n")  # under sample_frames:
    run_refused(capsys, scene, "sample_frames.orientation_weight", "finite")


def test_infinite_number_in_a_config_list(scene, capsys):
    check_refused(capsys, edit_config(scene, register_lidar__global_scale_factors=[1.0, float("inf")]),
                  "register_lidar.global_scale_factors", "finite")


def test_missing_input_folder_is_not_valid(scene, capsys):
    """`rdc config --check` said "valid" for it."""
    check_refused(capsys, edit_config(scene, input="no_such_folder"), "input", "no_such_folder", "not found")


def test_geographic_crs_is_not_valid(scene, capsys):
    check_refused(capsys, edit_config(scene, crs="EPSG:4326"), "crs", "not a projected CRS")


def test_unknown_crs_is_not_valid(scene, capsys):
    check_refused(capsys, edit_config(scene, crs="EPSG:99999999"), "crs", "unknown")


def test_cloud_crs_other_than_the_config_one(scene, capsys):
    line = check_refused(capsys, edit_config(scene, crs="EPSG:32631"), "scan.las", "EPSG:2154", "EPSG:32631")
    assert "set crs to the cloud's" in line


def test_manual_matrix_that_does_not_exist(scene, capsys):
    """register_lidar failed before doing anything and still dropped its done state: now the run is refused
    at the start, and nothing changes."""
    config = edit_config(scene, register_lidar__manual_matrix="align/missing.txt")
    run_refused(capsys, scene, "register_lidar.manual_matrix", "missing.txt", "not found", config=config,
                until="register_lidar")


def test_vocab_tree_matcher_without_its_file(scene, capsys):
    check_refused(capsys, edit_config(scene, sfm__matcher="vocab_tree"), "sfm.vocab_tree_path", "not found")


def test_only_with_until_is_refused(scene, capsys):
    """`--only sfm --until export` ran sfm and silently ignored --until."""
    before = snapshot(scene / "workspace")
    code, err = rdc(capsys, "run", "--config", scene / "scene.yaml", "--only", "sfm", "--until", "export")
    assert_refused(code, err, "--only sfm", "--until export")
    assert snapshot(scene / "workspace") == before


def test_misspelt_nested_key(scene, capsys):
    check_refused(capsys, edit_config(scene, sfm__matchr="exhaustive"), "sfm.matchr", "did you mean 'matcher'")


def test_wrong_type_of_a_value(scene, capsys):
    check_refused(capsys, edit_config(scene, sfm__max_image_size="big"), "sfm.max_image_size", "expected int")


def test_yaml_syntax_error_names_the_line(scene, capsys):
    (scene / "scene.yaml").write_text("input: input\nsfm:\n  matcher: [exhaustive\n")
    check_refused(capsys, scene / "scene.yaml", "scene.yaml", "line", "not valid YAML")


# --- the input's layout -------------------------------------------------------------------------------
def test_photo_group_named_like_a_video(scene, capsys):
    """Pictures/flight_orbit/ and Videos/flight_orbit.mp4: the 28 photos replaced the video's 60 frames."""
    shutil.copytree(scene / "input" / "Pictures" / "dslr", scene / "input" / "Pictures" / "flight_orbit")
    line = run_refused(capsys, scene, "Pictures/flight_orbit", "Videos/flight_orbit.mp4", until="export")
    assert "rename" in line


def test_photo_group_named_like_a_video_stops_the_steps_too(scene):
    """The library (Pipeline, no CLI check) is refused by prepare_pictures itself."""
    from rdc.config import load_config
    from rdc.errors import UserError

    shutil.copytree(scene / "input" / "Pictures" / "dslr", scene / "input" / "Pictures" / "flight_orbit")
    before = snapshot(scene / "workspace")
    with pytest.raises(UserError, match="flight_orbit.mp4 are both the sequence 'flight_orbit'"):
        Pipeline(load_config(scene / "scene.yaml")).run(until="prepare_videos")
    assert snapshot(scene / "workspace") == before


def test_two_videos_of_one_name(scene, capsys):
    (scene / "input" / "Videos" / "no_groundtruth").mkdir()
    shutil.copy(scene / "input" / "Videos" / "flight_pass.mp4", scene / "input" / "Videos" / "no_groundtruth")
    check_refused(capsys, scene / "scene.yaml", "Videos", "several videos named 'flight_pass'")


def test_no_cloud_with_lidar_auto(scene, capsys):
    (scene / "input" / "Lidar" / "scan.las").unlink()
    run_refused(capsys, scene, "lidar", "no point cloud", "lidar: none")


def test_input_folder_without_the_layout(scene, capsys):
    (scene / "elsewhere").mkdir()
    check_refused(capsys, edit_config(scene, input="elsewhere"), "input", "none of Lidar/, Pictures/, Videos/")


# --- photos -------------------------------------------------------------------------------------------
def test_truncated_jpeg_is_an_error_naming_it(scene, capsys):
    """A JPEG cut in half was registered as it was, exit 0."""
    data = (scene / PHOTO).read_bytes()
    replace_file(scene / PHOTO, data[: len(data) // 2])
    before = snapshot(scene / "input")
    line = run_refused(capsys, scene, "IMG_0003.jpg", "not a complete image")
    assert "truncated" in line
    assert snapshot(scene / "input") == before


def test_text_file_named_jpg(scene, capsys):
    replace_file(scene / PHOTO, "these are not pixels\n")
    run_refused(capsys, scene, "IMG_0003.jpg", "not a complete image")


def test_photo_of_another_size_is_left_out_with_a_warning(scene, capsys):
    """It was silently left out of the SfM (a group is one camera)."""
    from PIL import Image

    with Image.open(scene / PHOTO) as image:
        small = image.resize((image.width // 2, image.height // 2))
    (scene / PHOTO).unlink()
    small.save(scene / PHOTO, quality=95)
    before = snapshot(scene / "input")
    code, err = rdc(capsys, "run", "--config", scene / "scene.yaml", "--until", "prepare_pictures")
    assert code == 0 and "Traceback" not in err
    warning = next(line for line in err.splitlines() if "IMG_0003.jpg" in line)
    assert "left out" in warning and "320x240" in warning and "640x480" in warning
    table = (scene / "workspace" / "pictures" / "dslr" / "metadata.csv").read_text()
    assert "IMG_0003" not in table and "IMG_0004" in table
    assert snapshot(scene / "input") == before


# --- video metadata CSV ------------------------------------------------------------------------------------
def test_non_numeric_value_in_the_csv(scene, capsys):
    """`ValueError: could not convert string to float: 'abc'`, a traceback."""
    edit_csv(scene, lambda t: t.__setitem__("altitude", t["altitude"].where(t.index != 7, "abc")))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 9", "'altitude'", "'abc'", "not a number")


def test_missing_values_in_the_csv_are_frames_without_position(scene, capsys):
    """`nan` (numpy, pandas), `NaN`, `NA` (R) or nothing in latitude / longitude / altitude stopped the
    run ("'nan' is not a number"): each is a frame without position, which keeps its image."""
    import json

    import pandas as pd

    markers = {3: "nan", 4: "nan", 5: "NaN", 6: "NA", 7: ""}  # rows 3-7 of 60: a lost GPS fix
    original = pd.read_csv(scene / VIDEO_CSV)
    assert len(original) == 60 and original[["latitude", "longitude", "altitude"]].notna().all().all()

    def lose_fix(table):
        for row, marker in markers.items():
            table.loc[row, ["latitude", "longitude", "altitude"]] = marker
    edit_csv(scene, lose_fix)
    code, err = rdc(capsys, "run", "--config", scene / "scene.yaml", "--until", "prepare_videos")
    assert code == 0 and "Traceback" not in err, err
    video = scene / "workspace" / "videos" / "flight_orbit"
    table = pd.read_csv(video / "metadata.csv")
    assert len(table) == 60 and len(list((video / "frames").glob("*.jpg"))) == 60
    without = table[~table.location_valid.astype(bool)]
    assert without.frame.tolist() == sorted(markers) and without[["x", "y", "z"]].isna().all().all()
    assert table.drop(index=list(markers))[["x", "y", "z"]].notna().all().all()
    report = json.loads((scene / "workspace" / ".rdc" / "prepare_videos.json").read_text())["report"]
    assert report["videos"]["flight_orbit"]["missing_position"] == len(markers)
    assert report["videos"]["flight_orbit"]["located"] == 60 - len(markers)
    log = (scene / "workspace" / "logs" / "rdc.log").read_text()
    assert f"flight_orbit_metadata.csv: {len(markers)} of 60 frames without a position" in log


def test_a_word_in_a_position_column_still_stops(scene, capsys):
    """A missing-value marker is no value; any other word is still a mistake named by line and column."""
    edit_csv(scene, lambda t: t.__setitem__("latitude", t["latitude"].where(t.index != 4, "none yet")))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 6", "'latitude'", "'none yet'", "not a number")


def test_swapped_timestamps_in_the_csv(scene, capsys):
    """Accepted without a word."""
    def swap(table):
        table.loc[[4, 5], "time_us"] = table.loc[[5, 4], "time_us"].to_numpy()
    edit_csv(scene, swap)
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 7", "time_us", "must increase")


def test_gps_as_integers_scaled_by_1e7(scene, capsys):
    """Gave "0 with a position" and no reason."""
    def scale(table):
        for column in ("latitude", "longitude"):
            table[column] = (table[column].astype(float) * 1e7).round().astype(int).astype(str)
    edit_csv(scene, scale)
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 2", "latitude", "outside [-90, 90]", "1e7")


def test_longitude_out_of_range(scene, capsys):
    edit_csv(scene, lambda t: t.__setitem__("longitude", t["longitude"].where(t.index != 0, "200.5")))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 2", "longitude 200.5", "[-180, 180]")


def test_duplicate_frame_numbers_in_the_csv(scene, capsys):
    edit_csv(scene, lambda t: t.__setitem__("frame", t["frame"].where(t.index != 3, "2")))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "frame 2 appears twice")


def test_empty_time_in_the_csv(scene, capsys):
    edit_csv(scene, lambda t: t.__setitem__("time_us", t["time_us"].where(t.index != 10, None)))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 12", "'time_us' is empty")


def test_not_a_boolean_in_the_csv(scene, capsys):
    edit_csv(scene, lambda t: t.insert(len(t.columns), "location_valid", ["maybe"] + ["true"] * (len(t) - 1)))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "line 2", "'location_valid'", "true or false")


def test_half_a_position_group_in_the_csv(scene, capsys):
    edit_csv(scene, lambda t: t.pop("longitude"))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "missing column 'longitude'")


def test_csv_with_a_row_too_few(scene, capsys):
    edit_csv(scene, lambda t: t.drop(index=t.index[-1:]))
    run_refused(capsys, scene, "flight_orbit_metadata.csv", "59 rows", "60 frames")


def test_binary_garbage_as_csv(scene, capsys):
    replace_file(scene / VIDEO_CSV, bytes(range(256)) * 8)
    run_refused(capsys, scene, "flight_orbit_metadata.csv")


# --- videos and clouds --------------------------------------------------------------------------------------
def test_video_that_does_not_decode(scene, capsys):
    replace_file(scene / "input" / "Videos" / "flight_pass.mp4", b"\x00\x00\x00\x18ftypmp42" + b"\x17" * 4000)
    run_refused(capsys, scene, "flight_pass.mp4")


def test_cloud_in_millimetres(scene, capsys):
    """Got a warning blaming the CRS (the GPS fell kilometres from the cloud)."""
    path = scene / "input" / "Lidar" / "scan.las"
    scan = laspy.read(path)
    header = laspy.LasHeader(point_format=scan.header.point_format.id, version=scan.header.version)
    header.vlrs = scan.header.vlrs  # its CRS
    xyz = np.stack([scan.x, scan.y, scan.z], axis=1) * 1000
    header.offsets, header.scales = np.floor(xyz.min(axis=0)), np.ones(3)
    millimetres = laspy.LasData(header)
    millimetres.x, millimetres.y, millimetres.z = xyz.T
    for dimension in ("red", "green", "blue", "intensity", "gps_time"):
        setattr(millimetres, dimension, getattr(scan, dimension))
    path.unlink()
    millimetres.write(path)
    run_refused(capsys, scene, "scan.las", "look like millimetres", "x 0.001")


def test_truncated_cloud(scene, capsys):
    data = (scene / "input" / "Lidar" / "scan.las").read_bytes()
    replace_file(scene / "input" / "Lidar" / "scan.las", data[: len(data) // 3])
    run_refused(capsys, scene, "scan.las", "cannot read")


def test_cloud_in_an_unknown_format_beside_a_good_one(scene, capsys):
    (scene / "input" / "Lidar" / "extra.ply").write_text("ply\nformat ascii 1.0\nelement face 0\nend_header\n")
    run_refused(capsys, scene, "extra.ply", "PLY without a vertex element")


# --- rdc eval ---------------------------------------------------------------------------------------------
@pytest.fixture
def tiny_dataset(tmp_path):
    dataset, pred = tmp_path / "dataset", tmp_path / "pred"
    for folder in (dataset / "seq", pred / "seq"):
        folder.mkdir(parents=True)
    np.save(dataset / "seq" / "000000.npy", np.full((24, 32), 5.0, np.float32))
    np.save(pred / "seq" / "000000.npy", np.full((24, 32), 5.5, np.float32))
    return dataset, pred


def test_eval_prediction_of_the_wrong_shape(tiny_dataset, tmp_path, capsys):
    dataset, pred = tiny_dataset
    np.save(pred / "seq" / "000000.npy", np.ones((24, 32, 3), np.float32))
    code, err = rdc(capsys, "eval", "--dataset", dataset, "--pred", f"p={pred}", "--out", tmp_path / "r",
                    "--workers", 1)
    assert_refused(code, err, "seq/000000.npy", "(24, 32, 3)")


def test_eval_corrupt_npy(tiny_dataset, tmp_path, capsys):
    dataset, pred = tiny_dataset
    data = (pred / "seq" / "000000.npy").read_bytes()
    replace_file(pred / "seq" / "000000.npy", data[:200])
    code, err = rdc(capsys, "eval", "--dataset", dataset, "--pred", f"p={pred}", "--out", tmp_path / "r",
                    "--workers", 1)
    assert_refused(code, err, "seq/000000.npy", "not a readable .npy")


# --- the export: staging, a full disk, an unexpected failure -------------------------------------------------
@pytest.fixture(scope="module")
def exported_copy(synth_small_rendered, module_folder):
    """The session's rendered workspace (hard links: every step replaces files, none edits one in place)
    with a first complete export in its own output folder."""
    root = module_folder / "bad_export"
    shutil.copytree(synth_small_rendered["workspace"], root / "workspace", copy_function=os.link,
                    ignore=shutil.ignore_patterns("logs", ".tmp-*", ".resume"))
    config = yaml.safe_load(Path(synth_small_rendered["_config_path"]).read_text())
    config.update(input=synth_small_rendered["input"], workspace=str(root / "workspace"), output=str(root / "output"))
    config.setdefault("export", {})["video"] = False
    (root / "scene.yaml").write_text(yaml.safe_dump(config))
    assert main(["run", "--config", str(root / "scene.yaml"), "--only", "export"]) == 0
    return root


def _export_subprocess(root: Path, limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(root / "scene.yaml"),
                           "--only", "export"], capture_output=True, text=True,
                          preexec_fn=limit if limit_bytes else None)


def test_write_failure_during_export_keeps_the_previous_dataset(exported_copy):
    """A full disk (a 1 MB file-size limit: a depth map is 1.2 MB) crashed with a traceback and left 197
    of the dataset's 318 files."""
    root = exported_copy
    before, workspace = snapshot(root / "output"), snapshot(root / "workspace")
    assert len(before) > 100
    result = _export_subprocess(root, limit_bytes=1 << 20)
    line = assert_refused(result.returncode, result.stderr, "export", "000000.npy", "previous dataset", "intact")
    assert "written only in part" in line or "File too large" in line
    assert "needs about" in line and " MB" in line
    assert snapshot(root / "output") == before
    assert snapshot(root / "workspace") == workspace


def test_unexpected_failure_is_one_line_and_the_trace_in_the_log(exported_copy):
    root = exported_copy
    matrix = root / "workspace" / "registration" / "lidar_from_model.txt"
    original = matrix.read_bytes()
    before = snapshot(root / "output")
    try:
        replace_file(matrix, "a hand edit gone wrong\n")
        result = _export_subprocess(root)
    finally:
        replace_file(matrix, original)
    line = assert_refused(result.returncode, result.stderr, "unexpected ValueError", "rdc.log", exit_code=1)
    log_file = Path(line.split("full trace in ")[1].split(")")[0])
    assert "Traceback" in log_file.read_text()
    assert snapshot(root / "output") == before


def test_kitti_png_beside_png_photos_keeps_the_photo(tmp_path):
    """`export.kitti_png: true` with PNG photos wrote the depth PNG over the exported photo."""
    import cv2

    from rdc.geometry.camera import CameraModel
    from rdc.steps.export import export_sequence

    photo = tmp_path / "in" / "IMG_0001.png"
    photo.parent.mkdir()
    pixels = np.random.default_rng(0).integers(0, 255, (24, 32, 3), np.uint8)
    cv2.imwrite(str(photo), pixels)
    depth_dir = tmp_path / "depth"
    depth_dir.mkdir()
    np.save(depth_dir / "IMG_0001.npy", np.full((24, 32), 2.0, np.float32))
    camera = CameraModel("PINHOLE", 32, 24, np.array([30.0, 30.0, 16.0, 12.0]))
    section = {"output_width": 0, "video": False, "kitti_png": True}
    export_sequence(tmp_path / "out", ["IMG_0001"], [photo], [np.eye(4)[:3]], camera, depth_dir, None, None,
                    section, 2.0)
    assert (tmp_path / "out" / "IMG_0001.png").read_bytes() == photo.read_bytes()
    assert cv2.imread(str(tmp_path / "out" / "kitti_depth" / "IMG_0001.png"), cv2.IMREAD_UNCHANGED).max() == 512
