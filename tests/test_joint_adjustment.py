"""The joint adjustment of images against the scan and each other (rdc.geometry.joint_adjustment),
on cameras and points whose truth is known by construction."""

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

from rdc.geometry import image_to_scan as its
from rdc.geometry import joint_adjustment as ja
from rdc.geometry.camera import CameraModel
from rdc.geometry.image_poses import ImagePose, adjust_jointly
from rdc.geometry.poses import cam_from_world_matrix, camera_center, rotation_angle_deg

CAMERA = CameraModel("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def _scene(images=6, points=600, seed=0):
    """Cameras 2 m in front of a box of points, each looking at its centre from along a 1 m arc."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-1.0, -0.8, 3.0], [1.0, 0.8, 4.5], (points, 3))
    poses = {}
    for k in range(images):
        centre = np.array([-0.5 + k / (images - 1), 0.05 * k, 0.0])
        axis = np.array([0.0, 0.0, 3.7]) - centre
        z = axis / np.linalg.norm(axis)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        poses[f"pictures/g/{k}.jpg"] = cam_from_world_matrix(np.stack([x, np.cross(z, x), z], axis=1), centre)
    return xyz, poses


def _project(pose, xyz):
    return CAMERA.project(xyz @ pose[:, :3].T + pose[:, 3])


def _perturbed(pose, rng, metres=0.02, degrees=0.3):
    turn = Rotation.from_rotvec(np.radians(degrees) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
    return cam_from_world_matrix(pose[:, :3].T @ turn, camera_center(pose) + rng.normal(0, metres / np.sqrt(3), 3))


def _evidence(pose, xyz, rng, noise_px, rows):
    """Scan correspondences: the points of `rows`, their pixels with noise; a fifth held out."""
    pixels = _project(pose, xyz[rows]) + rng.normal(0, noise_px, (len(rows), 2))
    held = np.arange(len(rows)) % 5 == 0
    return ja.Evidence(CAMERA, pixels[~held], xyz[rows][~held], pixels[held], xyz[rows][held])


def test_a_camera_seeing_only_fixed_scan_points_lands_on_its_true_pose():
    """No track at all: each image alone against its exact correspondences (the fixed witness that
    COLMAP's two-observation tracks need must weigh nothing)."""
    rng = np.random.default_rng(1)
    xyz, truth = _scene(images=2)
    evidence = {n: _evidence(p, xyz, rng, 0.0, np.arange(200)) for n, p in truth.items()}
    starts = {n: _perturbed(p, rng) for n, p in truth.items()}
    adjusted, _ = ja.adjust({n: CAMERA for n in truth}, starts, evidence, [], np.zeros((0, 3)))
    for name, pose in truth.items():
        assert np.linalg.norm(camera_center(adjusted[name]) - camera_center(pose)) < 1e-6
        assert rotation_angle_deg(adjusted[name][:, :3], pose[:, :3]) < 1e-5


def test_tracks_triangulate_at_their_points_and_drop_a_wrong_observation():
    xyz, truth = _scene(images=4, points=50)
    names = sorted(truth)
    tracks = [[(n, _project(truth[n], xyz[[k]])[0]) for n in names] for k in range(50)]
    tracks[7][2] = (names[2], tracks[7][2][1] + [25.0, 0.0])  # a wrong match in one image
    tracks.append([(names[0], np.array([320.0, 240.0])), (names[0], np.array([321.0, 240.0]))])  # one ray twice
    points, kept = ja.triangulate(tracks, {n: CAMERA for n in names}, truth)
    assert len(kept) == 50 and len(kept[7]) == 3 and names[2] not in [n for n, _ in kept[7]]
    np.testing.assert_allclose(points, xyz[:50], atol=1e-9)


def _database(path, names, tracks):
    """A COLMAP database whose keypoints are the tracks' observations (image by image, in track
    order) and whose verified matches join each image to the next."""
    database = pycolmap.Database.open(str(path))
    camera_id = database.write_camera(CAMERA.to_pycolmap())
    for name in names:
        image_id = database.write_image(pycolmap.Image(name=name, camera_id=camera_id))
        database.write_keypoints(image_id, np.array([dict(t)[name] for t in tracks], np.float32))
    for image_id in range(1, len(names)):
        geometry = pycolmap.TwoViewGeometry()
        geometry.inlier_matches = np.repeat(np.arange(len(tracks), dtype=np.uint32)[:, None], 2, axis=1)
        database.write_two_view_geometry(image_id, image_id + 1, geometry)
    database.close()
    return path


def test_tracks_join_the_verified_matches_across_image_pairs(tmp_path):
    """The database's verified matches 0-1 and 1-2 make one track over three images; a chain that
    comes back to an image on another keypoint is no track."""
    path = tmp_path / "database.db"
    database = pycolmap.Database.open(str(path))
    camera_id = database.write_camera(pycolmap.Camera(model="PINHOLE", width=640, height=480,
                                                      params=[500, 500, 320, 240]))
    keypoints = np.arange(20, dtype=np.float32).reshape(10, 2) * 10
    for k in range(3):
        image_id = database.write_image(pycolmap.Image(name=f"pictures/g/{k}.jpg", camera_id=camera_id))
        database.write_keypoints(image_id, keypoints)
    for first, second, matches in ((1, 2, [[0, 1], [5, 5]]), (2, 3, [[1, 2], [5, 6]]), (1, 3, [[5, 7]])):
        geometry = pycolmap.TwoViewGeometry()
        geometry.inlier_matches = np.array(matches, dtype=np.uint32)
        database.write_two_view_geometry(first, second, geometry)
    database.close()
    names = [f"pictures/g/{k}.jpg" for k in range(3)]
    before = path.read_bytes()
    with ja.read_only(path) as database:
        tracks = ja.tracks_from_database(database, names)
        sizes = ja.database_sizes(database, names)
    assert len(tracks) == 1  # 5 (image 1) - 5 - 6 and 5 - 7 (image 3): image 3 twice, dropped
    assert [(n, tuple(xy)) for n, xy in tracks[0]] == [(names[0], (0.0, 10.0)), (names[1], (20.0, 30.0)),
                                                         (names[2], (40.0, 50.0))]
    assert sizes == {n: (640, 480) for n in names}
    assert path.read_bytes() == before  # the sfm step's output: COLMAP's open writes its schema to a copy


def test_tracks_between_the_images_beat_each_image_posed_alone_on_noisy_scan_correspondences():
    """Scan correspondences with 1.5 px of noise, 80 per image, exact feature tracks over all the
    images: together the poses are closer to the truth than each one fitted alone."""
    rng = np.random.default_rng(2)
    xyz, truth = _scene(images=6, points=800)
    names = sorted(truth)
    evidence = {n: _evidence(truth[n], xyz, rng, 1.5, rng.choice(400, 100, replace=False)) for n in names}
    alone = {}
    for name in names:
        pose, _ = its.pose_from_correspondences(evidence[name].fit2D, evidence[name].fit3D, CAMERA, 8.0, 10)
        alone[name] = np.asarray(pose)
    tracks = [[(n, _project(truth[n], xyz[[k]])[0] + rng.normal(0, 0.3, 2)) for n in names] for k in range(400, 800)]
    points, tracks = ja.triangulate(tracks, {n: CAMERA for n in names}, alone)
    adjusted, _ = ja.adjust({n: CAMERA for n in names}, alone, evidence, tracks, points)
    def off(poses):
        return np.array([np.linalg.norm(camera_center(poses[n]) - camera_center(truth[n])) for n in names])

    def turn(poses):
        return np.array([rotation_angle_deg(poses[n][:, :3], truth[n][:, :3]) for n in names])

    print(f"\ncentres alone {1000 * np.median(off(alone)):.1f} mm, together {1000 * np.median(off(adjusted)):.1f} mm")
    assert np.median(off(adjusted)) < 0.6 * np.median(off(alone)) and off(adjusted).max() < off(alone).max()
    assert np.median(turn(adjusted)) < np.median(turn(alone))


def test_an_adjusted_pose_the_held_out_correspondences_disagree_with_is_not_taken(tmp_path):
    """One image's scan correspondences are shifted 2.5 px (a wrong render of it): the adjustment,
    held by the other images' tracks, disagrees with its held-out correspondences, and it keeps the
    pose it had; the others take theirs."""
    rng = np.random.default_rng(3)
    xyz, truth = _scene(images=5, points=700)
    names = sorted(truth)
    images = []
    for k, name in enumerate(names):
        evidence = _evidence(truth[name], xyz, rng, 0.5, np.arange(150) + 100 * k)
        start = truth[name]
        if k == 2:
            evidence.fit2D, evidence.held2D = evidence.fit2D + [2.5, 0.0], evidence.held2D + [2.5, 0.0]
            start, _ = its.pose_from_correspondences(evidence.fit2D, evidence.fit3D, CAMERA, 3.0, 10)
        images.append(ImagePose(name, "confirmed", "", np.asarray(start)[:3].tolist(), 150, 120, 30, 0.5, None,
                                None, None, "scan", evidence=evidence))
    tracks = [[(n, _project(truth[n], xyz[[k]])[0]) for n in names] for k in range(500, 700)]
    report = adjust_jointly(images, _database(tmp_path / "database.db", names, tracks), 3.0)
    assert report["taken"] == 4 and [p.adjusted for p in images] == [True, True, False, True, True]
    assert "not taken" in images[2].adjustment and images[2].unadjusted_error_px is not None
    assert "evidence" not in images[0].as_dict() and images[0].as_dict()["adjusted"] is True


def test_a_camera_whose_focal_length_is_off_gets_it_back_from_the_scan(tmp_path):
    """The SfM's camera has its focal length 1 % long (the large preset's SfM: 0.1-0.5 %) and its
    images stand where the similarity put them, here their true poses: their held-out
    correspondences disagree with the wrong focal length (0.9 px), and adjusted with the
    intrinsics free the focal length comes back, the poses stay. With the intrinsics fixed the
    poses move along their axes to follow it. Images each posed alone with the wrong focal length
    already fit their correspondences (0.27 px): nothing contradicts it, and it is kept."""
    rng = np.random.default_rng(6)
    xyz, truth = _scene(images=5, points=800)
    names = sorted(truth)
    wrong = CameraModel("PINHOLE", 640, 480, (505.0, 505.0, 320.0, 240.0))
    placed, alone = [], []
    for k, name in enumerate(names):
        evidence = _evidence(truth[name], xyz, rng, 0.2, np.arange(120) + 120 * k)
        evidence.camera = wrong
        fitted, _ = its.pose_from_correspondences(evidence.fit2D, evidence.fit3D, wrong, 3.0, 10)
        for images, start in ((placed, truth[name]), (alone, fitted)):
            images.append(ImagePose(name, "confirmed", "", np.asarray(start)[:3].tolist(), 120, 96, 24, 0.5, None,
                                    None, None, "scan", evidence=evidence))
    tracks = [[(n, _project(truth[n], xyz[[k]])[0]) for n in names] for k in range(600, 800)]
    database = _database(tmp_path / "database.db", names, tracks)

    def off_mm(images):
        return np.median([1000 * np.linalg.norm(camera_center(np.asarray(p.cam_from_lidar)) - camera_center(truth[p.name]))
                          for p in images])

    fixed = [ImagePose(**{**p.__dict__}) for p in placed]
    adjust_jointly(fixed, database, 3.0)
    report = adjust_jointly(placed, database, 3.0, frozenset(names), only_free=True)
    focal = report["cameras"][names[0]].params
    print(f"\nfocal 505 -> {focal[0]:.2f}, {focal[1]:.2f}; held-out {report['unadjusted_error_px_median']:.2f} -> "
          f"{report['held_out_error_px_median']:.2f} px; centres {off_mm(placed):.1f} mm, "
          f"{off_mm(fixed):.1f} mm with the focal length fixed")
    assert abs(focal[0] - 500.0) < 1.0 and abs(focal[1] - 500.0) < 1.0  # measured 500.42, 500.49
    assert report["taken"] == 5 and report["intrinsics_refined"] == ["PINHOLE 640x480 f=505.0"]
    assert all(p.evidence.camera.params[0] == focal[0] for p in placed)
    assert off_mm(placed) < 3 and off_mm(fixed) > 5 * off_mm(placed)
    assert all(p.evidence.camera == wrong for p in fixed)  # no camera named free: its intrinsics stay
    report = adjust_jointly(alone, database, 3.0, frozenset(names), only_free=True)
    assert report["tried"] == 0 and not report["cameras"] and "does not contradict" in report["intrinsics_kept"][
        "PINHOLE 640x480 f=505.0"]
