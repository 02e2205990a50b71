"""The workspace folder: artifacts by relative path, atomic writes and per-step manifests.

A step's outputs are written under temporary names (`ctx.output(...)`) and renamed into place only
after the step returned; the manifest `.rdc/<step>.json` is written last, atomically. So a crash or a
kill -9 at any moment leaves either the old complete state or a step without manifest (pending).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

MANIFEST_DIR = ".rdc"
TMP_PREFIX = ".tmp-"
# Files above this size, and folders, are fingerprinted by name, size and mtime instead of content.
CONTENT_HASH_MAX_BYTES = 512 * 1024 * 1024


def write_text_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _file_digest(path: Path, hasher) -> None:
    stat = path.stat()
    if stat.st_size > CONTENT_HASH_MAX_BYTES:
        hasher.update(f"{stat.st_size}:{stat.st_mtime_ns}".encode())
        return
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            hasher.update(block)


def digest(path: Path) -> str:
    """Content digest of a file; for a folder, a digest of every file's relative name, size, mtime."""
    path = Path(path)
    if not path.exists():
        return "missing"
    hasher = hashlib.blake2b(digest_size=16)
    if path.is_file():
        _file_digest(path, hasher)
        return hasher.hexdigest()
    for root, dirs, files in os.walk(path):
        dirs.sort()
        for name in sorted(files):
            file_path = Path(root) / name
            stat = file_path.stat()
            rel = file_path.relative_to(path).as_posix()
            hasher.update(f"{rel}:{stat.st_size}:{stat.st_mtime_ns}\n".encode())
    return hasher.hexdigest()


def content_digest(path: Path) -> str:
    """Digest of the contents of a file or of every file of a folder (names included), whatever the
    files' times: a rewritten but identical artifact keeps it."""
    path = Path(path)
    if not path.exists():
        return "missing"
    hasher = hashlib.blake2b(digest_size=16)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file_path in files:
        hasher.update(file_path.relative_to(path).as_posix().encode() if file_path != path else b"")
        _file_digest(file_path, hasher)
    return hasher.hexdigest()


def remove_path(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


class Workspace:
    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, artifact: str) -> Path:
        return self.root / artifact

    def tmp_path(self, artifact: str) -> Path:
        final = self.path(artifact)
        return final.with_name(TMP_PREFIX + final.name)

    def resume_path(self, step_name: str) -> Path:
        """Per-unit results of an interrupted run, kept across failures (removed once the step is done)."""
        return self.root / ".resume" / step_name

    def manifest_path(self, step_name: str) -> Path:
        return self.root / MANIFEST_DIR / f"{step_name}.json"

    def read_manifest(self, step_name: str) -> dict | None:
        path = self.manifest_path(step_name)
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            return None  # a torn manifest cannot happen with atomic writes, but never trust it

    def write_manifest(self, step_name: str, manifest: dict) -> None:
        write_text_atomic(self.manifest_path(step_name), json.dumps(manifest, indent=2, default=str))

    def forget(self, step_name: str) -> None:
        """Remove a step's manifest so that it no longer looks done (before it reruns)."""
        path = self.manifest_path(step_name)
        if path.exists():
            path.unlink()

    def clear_tmp(self, artifacts: list[str]) -> None:
        for artifact in artifacts:
            remove_path(self.tmp_path(artifact))

    def commit(self, artifacts: list[str]) -> None:
        """Move each artifact written under its temporary name into place."""
        for artifact in artifacts:
            tmp, final = self.tmp_path(artifact), self.path(artifact)
            if not tmp.exists():
                continue
            remove_path(final)
            os.replace(tmp, final)


class StagedFolder:
    """Entries of a folder the user keeps (the dataset's sequences) built aside and swapped in only when
    all are complete: `with StagedFolder(output) as stage:` write into `stage`; on success each entry
    replaces its namesake in `output` (others stay), on any failure `output` is left as it was.

    The stage is a hidden folder inside `output`, so that the swap is a rename on one file system."""

    STAGE, PREVIOUS = ".rdc-staging", ".rdc-previous"

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.stage = self.folder / self.STAGE
        self.previous = self.folder / self.PREVIOUS

    def __enter__(self) -> Path:
        self._restore_interrupted_swap()
        remove_path(self.stage)
        self.stage.mkdir(parents=True)
        return self.stage

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            remove_path(self.stage)
            return False
        self._swap()
        return False

    def _swap(self) -> None:
        remove_path(self.previous)
        self.previous.mkdir()
        entries = sorted(self.stage.iterdir())
        for entry in entries:  # renames only: no space needed, nothing half-written
            if (self.folder / entry.name).exists() or (self.folder / entry.name).is_symlink():
                os.replace(self.folder / entry.name, self.previous / entry.name)
        for entry in entries:
            os.replace(entry, self.folder / entry.name)
        remove_path(self.previous)
        remove_path(self.stage)

    def _restore_interrupted_swap(self) -> None:
        """A swap killed between its renames left old entries aside: put back those not replaced."""
        if not self.previous.is_dir():
            return
        for entry in sorted(self.previous.iterdir()):
            if not (self.folder / entry.name).exists():
                os.replace(entry, self.folder / entry.name)
        remove_path(self.previous)


def interpolated_frames_digest(workspace_root: Path) -> str:
    """Content digest of the frames filter_trajectories interpolated (each video's interpolated.txt):
    what register_lidar poses against the scan, so that smoothing the trajectories again does not
    redo the registration."""
    lists = sorted((Path(workspace_root) / "trajectories").glob("*/interpolated.txt"))
    parts = [f"{p.parent.name}:{digest(p)}" for p in lists]
    return hashlib.blake2b("\n".join(parts).encode(), digest_size=16).hexdigest()


def sampled_videos_digest(workspace_root: Path) -> str:
    """Content digest of the metadata of the videos the frame sampling used (all of them before the
    first sampling): what the SfM depends on, so that adding a video does not redo it."""
    root = Path(workspace_root)
    used = root / "sampling" / "videos.txt"
    if used.is_file():
        videos = used.read_text().split()
    else:
        videos = sorted(p.parent.name for p in (root / "videos").glob("*/metadata.csv"))
    parts = [f"{v}:{digest(root / 'videos' / v / 'metadata.csv')}" for v in videos]
    return hashlib.blake2b("\n".join(parts).encode(), digest_size=16).hexdigest()
