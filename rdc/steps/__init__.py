"""Pipeline steps, one module each, in pipeline order. A step never imports another step."""

from rdc.steps import prepare_lidar, prepare_pictures, prepare_videos, sample_frames

ALL_STEPS = [
    prepare_lidar.STEP,
    prepare_pictures.STEP,
    prepare_videos.STEP,
    sample_frames.STEP,
]
