"""Evaluation protocols: which pixels count, how predictions are clipped and aligned, which metrics
the table shows. Each protocol is a set of defaults; every one of them can be overridden.

- rdc: this toolkit's own: 0.01 < gt < 250 m, predictions clipped to that range, no crop, pooled
  error functions of the paper plus the per-image means.
- kitti: the KITTI depth prediction devkit (evaluate_depth.cpp): every GT pixel > 0, predictions
  neither clipped nor cropped, missing predictions filled as the devkit's interpolateBackground
  does, SILog / sqErrorRel / absErrorRel / iRMSE per image, averaged over the images.
- monodepth2: evaluate_depth.py of monodepth2 (Eigen split): 1e-3 < gt < 80 m, the Garg crop
  (which monodepth2 applies on its "eigen" split), per-image median scaling, predictions clipped to
  [1e-3, 80] after scaling, abs_rel sq_rel rmse rmse_log a1-a3 per image, averaged.
- eigen: the supervised Eigen-split evaluation of BTS / AdaBins: 1e-3 < gt < 80 m, the Eigen crop,
  no scaling, silog log10 abs_rel sq_rel rmse rmse_log a1-a3 per image, averaged.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from rdc.errors import UserError

# (row start, row end, column start, column end) as shares of the height and the width, truncated to
# integers as monodepth2 and BTS do (np.int32 / int()).
CROPS = {
    "none": None,
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}
ALIGNMENTS = ("none", "median", "scale", "scale-shift")
ALIGN_PER = ("image", "sequence")
INVALID_POLICIES = ("fail", "exclude", "interpolate")

PROTOCOL_DEFAULTS = {
    "rdc": dict(min_depth=1e-2, max_depth=250.0, clip=True, crop="none", align="none", invalid="fail"),
    "kitti": dict(min_depth=0.0, max_depth=np.inf, clip=False, crop="none", align="none", invalid="interpolate"),
    "monodepth2": dict(min_depth=1e-3, max_depth=80.0, clip=True, crop="garg", align="median", invalid="fail"),
    "eigen": dict(min_depth=1e-3, max_depth=80.0, clip=True, crop="eigen", align="none", invalid="fail"),
}
PROTOCOL_COLUMNS = {
    "rdc": ("MAE", "MRE", "MLE", "SAE", "SLE", "P_1.25", "P_1.25^2", "P_1.25^3", "abs_rel", "sq_rel", "rmse",
            "rmse_log", "silog", "log10", "a1", "a2", "a3"),
    "kitti": ("SILog", "sqErrorRel", "absErrorRel", "iRMSE"),
    "monodepth2": ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"),
    "eigen": ("silog", "log10", "abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"),
}
PROTOCOLS = tuple(PROTOCOL_DEFAULTS)


GT_PIXELS = ("all", "measured")  # a dense dataset: every GT pixel, or only the scan points' own


@dataclass(frozen=True)
class Settings:
    protocol: str = "rdc"
    min_depth: float = 1e-2
    max_depth: float = 250.0
    clip: bool = True
    crop: str = "none"
    align: str = "none"
    align_per: str = "image"
    invalid: str = "fail"
    odometry: bool = False
    ranges: tuple = field(default_factory=tuple)
    gt_pixels: str = "all"  # measured: only the scan points' pixels of a dense dataset

    @property
    def columns(self) -> tuple:
        return PROTOCOL_COLUMNS[self.protocol]

    @property
    def clip_range(self) -> tuple[float, float]:
        return (self.min_depth, self.max_depth) if self.clip else (0.0, np.inf)

    def limits(self) -> np.ndarray:
        """(gt_min, gt_max, clip_lo, clip_hi) for the kernels."""
        return np.array([self.min_depth, self.max_depth, *self.clip_range], np.float64)

    def as_dict(self) -> dict:
        out = asdict(self)
        out["max_depth"] = None if not np.isfinite(self.max_depth) else self.max_depth
        out["ranges"] = list(self.ranges)
        out["crop_shares"] = CROPS[self.crop]
        return out


def resolve_settings(protocol: str = "rdc", min_depth: float | None = None, max_depth: float | None = None,
                     crop: str | None = None, align: str | None = None, align_per: str = "image",
                     invalid: str | None = None, scale: str = "none", ranges=None,
                     gt_pixels: str = "all") -> Settings:
    """The protocol's defaults, overridden by every option given (None: the protocol's)."""
    if protocol not in PROTOCOL_DEFAULTS:
        raise UserError(f"--protocol {protocol!r}: one of {', '.join(PROTOCOLS)}")
    base = PROTOCOL_DEFAULTS[protocol]
    if scale == "median":  # the older spelling of --align median
        if align not in (None, "none", "median"):
            raise UserError(f"--scale median and --align {align}: give one of them")
        align = "median"
    elif scale not in ("none", "odometry"):
        raise UserError(f"--scale {scale!r}: none, median or odometry")
    settings = Settings(
        protocol=protocol,
        min_depth=float(base["min_depth"] if min_depth is None else min_depth),
        max_depth=float(base["max_depth"] if max_depth is None else max_depth),
        clip=base["clip"], crop=base["crop"] if crop is None else crop,
        align=base["align"] if align is None else align, align_per=align_per,
        invalid=base["invalid"] if invalid is None else invalid, odometry=scale == "odometry",
        ranges=tuple(float(r) for r in (ranges or ())), gt_pixels=gt_pixels)
    check_settings(settings)
    return settings


def check_settings(s: Settings) -> None:
    if not 0 <= s.min_depth < s.max_depth:
        raise UserError(f"depth range {s.min_depth} to {s.max_depth} m: need 0 <= --min-depth < --max-depth")
    for option, value, allowed in (("--crop", s.crop, tuple(CROPS)), ("--align", s.align, ALIGNMENTS),
                                   ("--align-per", s.align_per, ALIGN_PER),
                                   ("--invalid", s.invalid, INVALID_POLICIES),
                                   ("--gt-pixels", s.gt_pixels, GT_PIXELS)):
        if value not in allowed:
            raise UserError(f"{option} {value!r}: one of {', '.join(allowed)}")
    if len(s.ranges) == 1 or any(b <= a for a, b in zip(s.ranges, s.ranges[1:])):
        raise UserError(f"--ranges {','.join(map(str, s.ranges))}: at least two increasing depths (m)")
    if s.odometry and s.align_per == "sequence" and s.align != "none":
        raise UserError("--scale odometry with --align-per sequence: the per-sequence alignment replaces "
                        "the odometry scale, give one of them")


def crop_window(shape: tuple[int, int], crop: str) -> np.ndarray:
    """(row0, row1, col0, col1) of the evaluated window of an image of `shape`."""
    h, w = shape[:2]
    shares = CROPS[crop]
    if shares is None:
        return np.array([0, h, 0, w], np.int64)
    top, bottom, left, right = shares
    return np.array([int(top * h), int(bottom * h), int(left * w), int(right * w)], np.int64)


def describe(s: Settings) -> list[tuple[str, str]]:
    """(setting, value) rows for summary.md."""
    upper = f"{s.max_depth:g} m" if np.isfinite(s.max_depth) else "inf"
    rows = [("protocol", s.protocol), ("ground truth counted", f"{s.min_depth:g} m < gt < {upper}"),
            ("prediction clipping", f"[{s.min_depth:g}, {upper}] after alignment" if s.clip else "none")]
    shares = CROPS[s.crop]
    rows.append(("crop", "none (whole image)" if shares is None else
                 f"{s.crop}: rows [{shares[0]} h, {shares[1]} h), columns [{shares[2]} w, {shares[3]} w)"))
    align = {"none": "none", "median": "median: pred * median(gt) / median(pred)",
             "scale": "scale: least squares in depth, pred * sum(gt pred) / sum(pred^2)",
             "scale-shift": "scale-shift: least squares in disparity, 1 / (s / pred + t), disparity >= 1 / max"}
    rows.append(("alignment", align[s.align] + (f", per {s.align_per}" if s.align != "none" else "")))
    rows.append(("odometry scale", "per frame, true / predicted displacement" if s.odometry else "none"))
    invalid = {"fail": "fail: counted as misses in every threshold metric (a1-a3, P_delta); error metrics over "
                       "the predicted pixels; density = predicted / GT pixels",
               "exclude": "exclude: left out of every metric (threshold metrics over predicted pixels only)",
               "interpolate": "interpolate: filled as the KITTI devkit does (interpolateBackground), then "
                              "scored; pixels it cannot fill count as misses"}
    rows.append(("missing predictions (NaN, inf, <= 0)", invalid[s.invalid]))
    if s.ranges:
        rows.append(("GT depth ranges (m)", ", ".join(f"[{a:g}, {b:g})" for a, b in zip(s.ranges, s.ranges[1:]))))
    return rows
