"""Pipeline steps, one module each, in pipeline order. A step never imports another step.

`ALL_STEPS`, every module's `STEP`, imports the step modules and their libraries (pycolmap, open3d,
scipy...): made on first use, for running. Listing, the status and the validation of step names
use `rdc.steps.catalog.light_steps()` instead: the same records read from the modules' source.
"""

import importlib

MODULES = ("prepare_lidar", "prepare_pictures", "prepare_videos", "sample_frames", "sfm", "georegister",
           "localize_videos", "filter_trajectories", "register_lidar", "occlusion_mesh", "render_depth",
           "render_flow", "export", "eval_subset")


def __getattr__(name: str):
    if name == "ALL_STEPS":
        steps = [importlib.import_module(f"rdc.steps.{module}").STEP for module in MODULES]
        globals()["ALL_STEPS"] = steps
        return steps
    raise AttributeError(f"module 'rdc.steps' has no attribute {name!r}")
