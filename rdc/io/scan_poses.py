"""Every frame's pose in the scan's frame, as register_lidar left them (registration/): an image's
own pose against the scan where register_lidar confirmed one (image_poses.json), nothing for an
image it could not confirm (no ground truth), and a video frame moved like the confirmed images of
its video on either side of it (the correction interpolated along the video); the similarity
(lidar_from_model.txt) alone where no image was posed on its own (a workspace from before, or
`register_lidar.image_poses: false`). A camera whose intrinsics register_lidar refined against the
scan (an image's `refined_camera`) is every frame's of its sequence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from rdc.geometry.camera import CameraModel
from rdc.geometry.poses import cam_from_world_matrix, camera_center
from rdc.geometry.sim3 import Sim3
from rdc.io.colmap import model_poses

IMAGE_POSES = "image_poses.json"


class ScanPoses:
    def __init__(self, registration_dir: Path):
        registration_dir = Path(registration_dir)
        path = registration_dir / IMAGE_POSES
        self._hold(np.loadtxt(registration_dir / "lidar_from_model.txt"),
                   json.loads(path.read_text())["images"] if path.is_file() else {})

    @classmethod
    def of(cls, lidar_from_model: np.ndarray, images: dict) -> "ScanPoses":
        """The poses register_lidar is about to write (`images`: image_poses.json's entries)."""
        poses = cls.__new__(cls)
        poses._hold(lidar_from_model, images)
        return poses

    def _hold(self, lidar_from_model: np.ndarray, images: dict) -> None:
        self.lidar_from_model = Sim3.from_matrix(np.asarray(lidar_from_model, float))
        self.images = images
        self.refined_cameras = {_sequence(name): CameraModel.from_dict(entry["refined_camera"])
                                for name, entry in sorted(self.images.items()) if entry.get("refined_camera")
                                and entry["status"] == "confirmed"}

    def camera(self, name: str, camera: CameraModel) -> CameraModel:
        """The camera of image `name` (`camera`: the model's): its sequence's intrinsics refined
        against the scan where register_lidar refined them for a camera like it."""
        refined = self.refined_cameras.get(_sequence(name))
        if refined is None or (refined.model, refined.width, refined.height) != (camera.model, camera.width,
                                                                                  camera.height):
            return camera
        return refined

    def similarity_pose(self, cam_from_model: np.ndarray) -> np.ndarray:
        return self.lidar_from_model.transform_cam_from_world(cam_from_model)

    def confirmed(self, name: str) -> np.ndarray | None:
        entry = self.images.get(name)
        return np.asarray(entry["cam_from_lidar"], float) if entry and entry["status"] == "confirmed" else None

    def photo(self, name: str, cam_from_model: np.ndarray) -> np.ndarray | None:
        """cam_from_lidar of a photo: its own where confirmed against the scan, None where it was
        checked and not confirmed (no ground truth), the similarity's where it was never checked."""
        if name in self.images:
            return self.confirmed(name)
        return self.similarity_pose(cam_from_model)

    def video(self, names: list[str], cam_from_model: list[np.ndarray | None]) -> list[np.ndarray | None]:
        """cam_from_lidar of a video's frames in order (None where the frame has no pose): each moved
        like the confirmed frames before and after it (their centre's shift and their rotation's
        change, both in the scan's frame, interpolated by frame index; held beyond the ends). A
        confirmed frame that register_lidar posed beyond the SfM's (`video_frame`: where the
        localization is weakest) takes its own pose and moves no other: its move is its localization's
        or interpolation's own error, which its neighbours do not share."""
        moved = self._moved_like_anchors(names, cam_from_model)
        alone = [self._posed_alone(name) for name in names]
        return [own if pose is not None and own is not None else pose for pose, own in zip(moved, alone)]

    def _posed_alone(self, name: str) -> np.ndarray | None:
        """cam_from_lidar of a confirmed video frame register_lidar posed beyond the SfM's, else None."""
        return self.confirmed(name) if self.images.get(name, {}).get("video_frame") else None

    def _moved_like_anchors(self, names: list[str], cam_from_model: list) -> list[np.ndarray | None]:
        similarity = [None if pose is None else self.similarity_pose(pose) for pose in cam_from_model]
        anchors = [(k, self.confirmed(name), similarity[k]) for k, name in enumerate(names)
                   if similarity[k] is not None and self.confirmed(name) is not None
                   and not self.images[name].get("video_frame")]
        if not anchors:
            return similarity
        order = np.array([_frame_order(n)[1] if _frame_order(n)[0] == 0 else k for k, n in enumerate(names)], float)
        index = order[[k for k, _, _ in anchors]]
        turns = Rotation.from_matrix([refined[:, :3].T @ start[:, :3] for _, refined, start in anchors])
        shifts = np.array([camera_center(refined) - camera_center(start) for _, refined, start in anchors])
        slerp = Slerp(index, turns) if len(anchors) > 1 else None
        out = []
        for k, pose in enumerate(similarity):
            if pose is None:
                out.append(None)
                continue
            at = float(np.clip(order[k], index[0], index[-1]))
            turn = (slerp([at])[0] if slerp else turns[0]).as_matrix()
            shift = np.array([np.interp(at, index, shifts[:, i]) for i in range(3)])
            world_from_cam = turn @ pose[:, :3].T
            out.append(cam_from_world_matrix(world_from_cam, camera_center(pose) + shift))
        return out

    def of_model(self, reconstruction, video: bool) -> dict[str, np.ndarray]:
        """{image name: cam_from_lidar} of a model's registered images: a video's trajectory in frame
        order, each frame moved like its video's confirmed frames; photos without the unconfirmed."""
        poses = model_poses(reconstruction)
        names = sorted(poses, key=_frame_order)
        if video:
            return {n: p for n, p in zip(names, self.video(names, [poses[n] for n in names])) if p is not None}
        photos = {n: self.photo(n, poses[n]) for n in names}
        return {n: p for n, p in photos.items() if p is not None}

    def photo_groups(self, reconstruction) -> dict[str, list[tuple[str, CameraModel, np.ndarray]]]:
        """{group: [(image name, camera, cam_from_lidar)] by name} of every photo with a pose: the
        model's (without the unconfirmed) and those posed against the scan with no model holding
        them (the SfM made none; image_poses.json carries their camera)."""
        poses = self.of_model(reconstruction, video=False)
        frames = [(name, self.camera(name, CameraModel.from_pycolmap(reconstruction.find_image_with_name(name).camera)),
                   pose) for name, pose in poses.items()]
        frames += [frame for frame in self.without_model() if frame[0] not in poses]
        groups: dict[str, list] = {}
        for frame in sorted(frames, key=lambda f: f[0]):
            if frame[0].startswith("pictures/"):
                groups.setdefault(frame[0].split("/")[1], []).append(frame)
        return dict(sorted(groups.items()))

    def without_model(self) -> list[tuple[str, CameraModel, np.ndarray]]:
        """[(image name, camera, cam_from_lidar)] of the confirmed images that image_poses.json gives
        a camera: those posed against the scan with no model holding them."""
        return [(name, CameraModel.from_dict(entry["camera"]), np.asarray(entry["cam_from_lidar"], float))
                for name, entry in sorted(self.images.items()) if "camera" in entry and entry["status"] == "confirmed"]

    def unconfirmed(self) -> list[str]:
        return sorted(n for n, entry in self.images.items() if entry["status"] != "confirmed")


def _sequence(name: str) -> str:
    """An image's sequence: 'videos/<video>' or 'pictures/<group>'."""
    return "/".join(Path(name).parts[:2])


def _frame_order(name: str):
    stem = Path(name).stem
    return (0, int(stem), name) if stem.isdigit() else (1, 0, name)
