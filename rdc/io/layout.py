"""The input folder's layout: photo groups in Pictures/, videos in Videos/, and their sequence names.

Every photo group and every video becomes one sequence of the dataset (`<output>/<sequence>/`), so
their names must be unique across both.
"""

from __future__ import annotations

from pathlib import Path

from rdc.errors import UserError
from rdc.io.video import VIDEO_SUFFIXES

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".orf", ".rw2", ".raf")
LOOSE_PHOTOS_GROUP = "pictures"


def find_groups(folder: Path) -> dict[str, list[Path]]:
    """{group: images}: each sub-folder is a camera; loose images form the group 'pictures'."""
    groups: dict[str, list[Path]] = {}
    if not folder.is_dir():
        return groups
    for path in sorted(folder.rglob("*")):
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES + RAW_SUFFIXES:
            continue
        rel = path.relative_to(folder)
        group = rel.parts[0] if len(rel.parts) > 1 else LOOSE_PHOTOS_GROUP
        groups.setdefault(group, []).append(path)
    return groups


def find_videos(folder: Path) -> list[tuple[Path, bool]]:
    """(video, no_groundtruth) for Videos/*.mp4... and Videos/no_groundtruth/*."""
    found = []
    for sub, no_gt in ((folder, False), (folder / "no_groundtruth", True)):
        if sub.is_dir():
            found += [(p, no_gt) for p in sorted(sub.iterdir())
                      if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES]
    stems = [p.stem for p, _ in found]
    duplicates = sorted({s for s in stems if stems.count(s) > 1})
    if duplicates:
        raise UserError(f"{folder}: several videos named {duplicates[0]!r}; video names must be unique")
    return found


def group_source(pictures: Path, group: str) -> Path:
    """What the user sees as the group: its folder, or Pictures/ itself for loose photos."""
    folder = pictures / group
    return folder if folder.is_dir() else pictures


def sequence_clash(input_dir: Path) -> str | None:
    """A one-line message when a photo group and a video share a sequence name, else None."""
    input_dir = Path(input_dir)
    groups = find_groups(input_dir / "Pictures")
    for video, _ in find_videos(input_dir / "Videos"):
        if video.stem in groups:
            group = group_source(input_dir / "Pictures", video.stem)
            return (f"{group}{'/' if group.is_dir() else ''} and {video} are both the sequence {video.stem!r}: "
                    "the export would write one over the other; rename the folder or the video")
    return None


def check_unique_sequences(input_dir: Path) -> None:
    clash = sequence_clash(input_dir)
    if clash:
        raise UserError(clash)
