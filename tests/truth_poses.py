"""The synthetic scene's true poses by image name, as the pipeline's models name the images."""

from rdc.io.poses import read_poses_txt


def true_poses(root, sequence, renamed_to=None):
    """{image name: true cam_from_world} of `truth/<sequence>`; `renamed_to`: the same frames under
    another sequence's name (a video copied under a new name)."""
    names = (root / "truth" / sequence / "frames.txt").read_text().split()
    poses = read_poses_txt(root / "truth" / sequence / "cam_from_world.txt")
    name = renamed_to or sequence
    prefix = f"pictures/{name}/" if sequence == "dslr" else f"videos/{name}/frames/"
    return {f"{prefix}{n}.jpg": p for n, p in zip(names, poses)}
