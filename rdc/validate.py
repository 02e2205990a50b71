"""Checks of a loaded config against the disk, before anything runs: paths, the input's layout, the CRS
and the scan's own CRS, files named by the config. `rdc config --check` and `rdc run` use them.

`validate_config(config)` returns every `Problem` found (errors and warnings), each one line naming
the key or the file; `check_config(config)` raises the first error as a UserError and logs the
warnings. Nothing here writes anything.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from rdc.errors import ConfigError, UserError

log = logging.getLogger("rdc.validate")

ERROR, WARNING = "error", "warning"
INPUT_FOLDERS = ("Lidar", "Pictures", "Videos")


@dataclass(frozen=True)
class Problem:
    where: str  # the config key or the file the problem is about
    message: str  # one line, saying what to do
    severity: str = ERROR

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def path_problems(config: dict, existence: bool = True) -> list[Problem]:
    """rdc never writes inside the input folder: output and workspace may not be in it nor hold it.
    With `existence`, also the input folder's existence and whether output and workspace can be written."""
    problems = []
    if not config.get("input"):
        return [Problem("input", "required, the folder holding Lidar/, Pictures/ and Videos/")]
    source = Path(config["input"]).resolve()
    for key in ("output", "workspace"):
        target = Path(config[key]).resolve()
        if _inside(target, source):
            problems.append(Problem(key, f"{target} is inside the input folder {source}: rdc never writes there "
                                    "(the export replaces whole folders); choose a folder outside the input"))
        elif _inside(source, target):
            problems.append(Problem(key, f"{target} holds the input folder {source}: choose a folder that does not "
                                    "contain the input"))
    if Path(config["output"]).resolve() == Path(config["workspace"]).resolve():
        problems.append(Problem("output", f"{config['output']} is also the workspace: give them different folders"))
    if existence:
        problems += _existence_problems(config, source)
    return problems


def _existence_problems(config: dict, source: Path) -> list[Problem]:
    if not source.exists():
        return [Problem("input", f"{source} not found")]
    if not source.is_dir():
        return [Problem("input", f"{source} is not a folder")]
    problems = []
    for key in ("output", "workspace"):
        target = Path(config[key])
        existing = next((p for p in (target, *target.parents) if p.exists()), None)
        if existing is not None and not existing.is_dir():
            problems.append(Problem(key, f"{existing} is a file, not a folder"))
        elif existing is not None and not os.access(existing, os.W_OK | os.X_OK, effective_ids=True):
            problems.append(Problem(key, f"{existing} is not writable (permission denied)"))
    return problems


def layout_problems(config: dict) -> list[Problem]:
    """The input holds something to work on, a scan when lidar is auto, unique sequence names."""
    from rdc.io.layout import find_groups, find_videos, sequence_clash
    from rdc.io.pointcloud import CLOUD_SUFFIXES, find_clouds

    source = Path(config["input"])
    if not any((source / name).is_dir() for name in INPUT_FOLDERS):
        return [Problem("input", f"{source} holds none of {', '.join(n + '/' for n in INPUT_FOLDERS)}: is it the "
                        "right folder? (docs/formats.md)")]
    problems = []
    if config.get("lidar") == "auto" and not find_clouds(source / "Lidar"):
        problems.append(Problem("lidar", f"no point cloud in {source / 'Lidar'} ({', '.join(CLOUD_SUFFIXES)}); "
                                "add the scan, or set lidar: none"))
    try:
        videos = find_videos(source / "Videos")
        clash = sequence_clash(source)
    except UserError as exc:
        return problems + [Problem("input", str(exc))]
    if not videos and not find_groups(source / "Pictures"):
        problems.append(Problem("input", f"no photo in {source / 'Pictures'} and no video in {source / 'Videos'}: "
                                "only the scan can be prepared", WARNING))
    if clash:
        problems.append(Problem("input", clash))
    return problems


def crs_problems(config: dict) -> list[Problem]:
    """The config's CRS is projected; every LAS/LAZ cloud that declares a CRS declares the same one."""
    from rdc.io.geo import projected_crs

    try:
        crs = projected_crs(config["crs"])
    except UserError as exc:
        return [Problem("crs", str(exc).removeprefix("crs: "))]
    if config.get("lidar") != "auto":
        return []
    from rdc.io.pointcloud import find_clouds

    problems = []
    for path in find_clouds(Path(config["input"]) / "Lidar"):
        declared = declared_crs(path)
        if declared is not None and not same_horizontal_crs(declared, crs):
            problems.append(Problem(str(path), f"the cloud's CRS is {_crs_name(declared)} but crs: {config['crs']} "
                                    f"({crs.name}); set crs to the cloud's, or reproject the cloud"))
    return problems


def declared_crs(path: Path):
    """The CRS a LAS/LAZ header declares (pyproj CRS), else None (other formats carry none)."""
    if path.suffix.lower() not in (".las", ".laz"):
        return None
    import laspy

    try:
        with laspy.open(str(path)) as reader:
            return reader.header.parse_crs()
    except Exception:  # an unreadable header is prepare_lidar's error to report, with its reason
        return None


def same_horizontal_crs(a, b) -> bool:
    def horizontal(crs):
        return crs.sub_crs_list[0] if crs.is_compound and crs.sub_crs_list else crs

    a, b = horizontal(a), horizontal(b)
    if a.to_epsg() is not None and a.to_epsg() == b.to_epsg():
        return True
    return a.equals(b, ignore_axis_order=True)


def _crs_name(crs) -> str:
    epsg = crs.to_epsg()
    return f"EPSG:{epsg} ({crs.name})" if epsg else crs.name


def file_problems(config: dict) -> list[Problem]:
    """Files the config names exist."""
    problems = []
    manual = config.get("register_lidar", {}).get("manual_matrix")
    if manual and not Path(manual).is_file():
        problems.append(Problem("register_lidar.manual_matrix", f"{manual} not found"))
    sfm = config.get("sfm", {})
    if sfm.get("matcher") == "vocab_tree" and not Path(sfm.get("vocab_tree_path") or "").is_file():
        problems.append(Problem("sfm.vocab_tree_path", f"{sfm.get('vocab_tree_path') or '(empty)'} not found: "
                                "matcher vocab_tree needs the vocabulary tree file"))
    return problems


def validate_config(config: dict) -> list[Problem]:
    """Every problem of a loaded config (`rdc.config.load_config`) against the disk, errors first."""
    problems = path_problems(config)
    if not any(p.severity == ERROR for p in problems):  # folders to fix first: the rest may follow from them
        problems += layout_problems(config)
        problems += crs_problems(config)
        problems += file_problems(config)
    return sorted(problems, key=lambda p: p.severity != ERROR)


def first_error(problems: list[Problem]) -> None:
    """Raise the first error of `problems` as a one-line ConfigError; log the warnings."""
    for problem in problems:
        if problem.severity == ERROR:
            raise ConfigError(str(problem))
    for problem in problems:
        log.warning(str(problem))


def check_config(config: dict) -> None:
    """What `rdc run` does before any step: the first error stops it, warnings are logged."""
    first_error(validate_config(config))
