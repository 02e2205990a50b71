"""The figures of `rdc eval` as SVG, written directly: line charts on linear or log axes, and grids of
colour-mapped images (embedded PNG) with colour bars. No plotting library: importing matplotlib and
laying out its figures cost more than scoring a hundred frames (issue 27)."""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf")
FONT = 'font-family="DejaVu Sans, Helvetica, Arial, sans-serif"'
CHAR_W = 6.6  # mean width of a 12 px character, for the layout


def log_ticks(lo: float, hi: float) -> list[float]:
    """The finest of 1-1.5-2-3-5-7, 1-2-5, 1-3 or decade ticks with at most 9 between lo and hi (round
    linear ticks when fewer than two fall between, on a span narrower than 1-1.5)."""
    decades = range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
    for subs in ((1, 1.5, 2, 3, 5, 7), (1, 2, 5), (1, 3), (1,)):
        ticks = [s * 10.0 ** d for d in decades for s in subs if lo <= s * 10.0 ** d <= hi]
        if len(ticks) <= 9:
            break
    return ticks if len(ticks) >= 2 else linear_ticks(lo, hi, 5)


def linear_ticks(lo: float, hi: float, most: int = 8) -> list[float]:
    """Round ticks (1, 2 or 5 times a power of ten apart), at most `most` of them."""
    if not hi > lo:
        return [lo]
    raw = (hi - lo) / most
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9)
    return [k * step for k in range(first, math.floor(hi / step + 1e-9) + 1)]


def tick_label(value: float) -> str:
    return f"{value:.3g}"


def _text(x, y, text, size=12, anchor="start", colour="#000", rotate: float | None = None) -> str:
    turn = f' transform="rotate({rotate:g} {x:.1f} {y:.1f})"' if rotate is not None else ""
    return (f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size}" text-anchor="{anchor}" fill="{colour}"'
            f'{turn}>{html.escape(str(text))}</text>')


def _document(width: float, height: float, body: list[str]) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
            f'viewBox="0 0 {width:.0f} {height:.0f}" {FONT}>\n<rect width="100%" height="100%" fill="#fff"/>\n'
            + "\n".join(body) + "\n</svg>\n")


@dataclass
class Axis:
    label: str = ""
    log: bool = False
    lo: float | None = None
    hi: float | None = None

    def fit(self, values: np.ndarray) -> None:
        """Limits from the data where none were set."""
        values = values[np.isfinite(values) & ((values > 0) if self.log else True)]
        if self.lo is not None and self.hi is not None:
            return
        if not values.size:
            lo, hi = (1.0, 10.0) if self.log else (0.0, 1.0)
        elif self.log:
            lo, hi = values.min() / 1.1, values.max() * 1.1
        else:
            pad = 0.05 * (values.max() - values.min()) or 0.5
            lo, hi = values.min() - pad, values.max() + pad
        self.lo = lo if self.lo is None else self.lo
        self.hi = hi if self.hi is None else self.hi

    def unit(self, values) -> np.ndarray:
        """0 at lo, 1 at hi; NaN where a log axis gets a value <= 0."""
        values = np.asarray(values, float)
        if self.log:
            with np.errstate(invalid="ignore", divide="ignore"):
                return (np.log(np.where(values > 0, values, np.nan)) - math.log(self.lo)) / math.log(self.hi / self.lo)
        return (values - self.lo) / (self.hi - self.lo)

    def ticks(self) -> list[float]:
        return log_ticks(self.lo, self.hi) if self.log else linear_ticks(self.lo, self.hi)


@dataclass
class Chart:
    """Lines, 25-75 % style bands and vertical markers on one pair of axes, with a legend and notes."""
    title: str = ""
    x: Axis = field(default_factory=Axis)
    y: Axis = field(default_factory=Axis)
    width: float = 800
    height: float = 550
    grid: bool = True
    notes: list[str] = field(default_factory=list)
    _lines: list = field(default_factory=list)
    _bands: list = field(default_factory=list)
    _marks: list = field(default_factory=list)

    def line(self, x, y, label: str | None = None, markers: bool = False) -> str:
        colour = PALETTE[len(self._lines) % len(PALETTE)]
        self._lines.append((np.asarray(x, float), np.asarray(y, float), label, markers, colour))
        return colour

    def band(self, x, lo, hi, colour: str) -> None:
        self._bands.append((np.asarray(x, float), np.asarray(lo, float), np.asarray(hi, float), colour))

    def vline(self, x: float) -> None:
        self._marks.append(float(x))

    def save(self, path: Path) -> Path:
        Path(path).write_text(self.svg())
        return Path(path)

    def svg(self) -> str:
        xs = [a for a, *_ in self._lines] + [a for a, *_ in self._bands]
        ys = [b for _, b, *_ in self._lines] + [v for _, lo, hi, _ in self._bands for v in (lo, hi)]
        self.x.fit(np.concatenate(xs) if xs else np.zeros(0))
        self.y.fit(np.concatenate(ys) if ys else np.zeros(0))
        label_lines = self.y.label.split("\n")
        left = 62 + 15 * len(label_lines)
        top, right = (36 if self.title else 14), 18
        bottom = 54 + 13 * len(self.notes)
        w, h = self.width - left - right, self.height - top - bottom
        px = lambda v: left + w * self.x.unit(v)  # noqa: E731
        py = lambda v: top + h * (1 - self.y.unit(v))  # noqa: E731
        body = [f'<clipPath id="plot"><rect x="{left}" y="{top}" width="{w:.1f}" height="{h:.1f}"/></clipPath>']
        for tick in self.x.ticks():
            x = float(px(tick))
            if self.grid:
                body.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + h:.1f}" stroke="#000" '
                            'stroke-opacity="0.12"/>')
            body.append(_text(x, top + h + 16, tick_label(tick), anchor="middle"))
        for tick in self.y.ticks():
            y = float(py(tick))
            if self.grid:
                body.append(f'<line x1="{left}" y1="{y:.1f}" x2="{left + w:.1f}" y2="{y:.1f}" stroke="#000" '
                            'stroke-opacity="0.12"/>')
            body.append(_text(left - 5, y + 4, tick_label(tick), anchor="end"))
        clip = '<g clip-path="url(#plot)">'
        body.append(clip)
        for x, lo, hi, colour in self._bands:
            keep = np.isfinite(px(x)) & np.isfinite(py(lo)) & np.isfinite(py(hi))
            if keep.sum() >= 2:
                ring = list(zip(px(x[keep]), py(hi[keep]))) + list(zip(px(x[keep]), py(lo[keep])))[::-1]
                body.append(f'<polygon points="{_points(ring)}" fill="{colour}" fill-opacity="0.2"/>')
        for mark in self._marks:
            x = float(px(mark))
            body.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + h:.1f}" stroke="#808080" '
                        'stroke-width="0.8" stroke-dasharray="2,3"/>')
        for x, y, _, markers, colour in self._lines:
            u, v = px(x), py(y)
            for run in _finite_runs(u, v):
                body.append(f'<polyline points="{_points(run)}" fill="none" stroke="{colour}" stroke-width="1.5"/>')
            if markers:
                body += [f'<circle cx="{a:.1f}" cy="{b:.1f}" r="2.5" fill="{colour}"/>'
                         for a, b in zip(u, v) if np.isfinite(a) and np.isfinite(b)]
        body.append("</g>")
        body.append(f'<rect x="{left}" y="{top}" width="{w:.1f}" height="{h:.1f}" fill="none" stroke="#000"/>')
        if self.title:
            body.append(_text(left + w / 2, 22, self.title, size=13, anchor="middle"))
        body.append(_text(left + w / 2, top + h + 36, self.x.label, anchor="middle"))
        for k, line in enumerate(label_lines):
            x = 18 + 15 * k
            body.append(_text(x, top + h / 2, line, anchor="middle", rotate=-90))
        body += self._legend(left + w, top)
        for k, note in enumerate(self.notes):
            body.append(_text(8, self.height - 10 - 13 * (len(self.notes) - 1 - k), note, size=10.5,
                              colour="#696969"))
        return _document(self.width, self.height, body)

    def _legend(self, right: float, top: float) -> list[str]:
        entries = [(label, colour) for _, _, label, _, colour in self._lines if label]
        if not entries:
            return []
        width = 34 + CHAR_W * max(len(label) for label, _ in entries)
        x, y = right - width - 8, top + 8
        out = [f'<rect x="{x:.1f}" y="{y:.1f}" width="{width:.1f}" height="{8 + 18 * len(entries)}" fill="#fff" '
               'fill-opacity="0.85" stroke="#ccc"/>']
        for k, (label, colour) in enumerate(entries):
            row = y + 15 + 18 * k
            out.append(f'<line x1="{x + 6:.1f}" y1="{row - 4:.1f}" x2="{x + 26:.1f}" y2="{row - 4:.1f}" '
                       f'stroke="{colour}" stroke-width="2"/>')
            out.append(_text(x + 30, row, label))
        return out


def _points(pairs) -> str:
    return " ".join(f"{a:.1f},{b:.1f}" for a, b in pairs)


def _finite_runs(u: np.ndarray, v: np.ndarray) -> list[list[tuple[float, float]]]:
    """The polyline split where a value is missing (a bin without pixels is no point of the line)."""
    runs, current = [], []
    for a, b in zip(u, v):
        if np.isfinite(a) and np.isfinite(b):
            current.append((a, b))
        elif current:
            runs.append(current)
            current = []
    return [r for r in runs + [current] if r]


# ---- images --------------------------------------------------------------------------------------------

def colour_mapped(values: np.ndarray, vmin: float, vmax: float, colormap: int, bad=(0, 0, 0)) -> np.ndarray:
    """(H, W, 3) RGB uint8 of `values` through an OpenCV colormap over [vmin, vmax] (beyond: the end
    colours), `bad` where a value is not finite."""
    values = np.asarray(values, np.float64)
    finite = np.isfinite(values)
    scaled = np.zeros(values.shape, np.uint8)
    span = max(vmax - vmin, 1e-12)
    scaled[finite] = np.clip(np.round((values[finite] - vmin) / span * 255), 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(scaled, colormap)[:, :, ::-1].copy()
    rgb[~finite] = bad
    return rgb


def image_uri(rgb: np.ndarray, jpeg: bool = False, quality: int = 88) -> str:
    """An RGB image as a PNG (or JPEG at `quality`) data URI."""
    ok, data = cv2.imencode(".jpg" if jpeg else ".png", np.ascontiguousarray(rgb[:, :, ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, quality] if jpeg else [cv2.IMWRITE_PNG_COMPRESSION, 3])
    kind = "jpeg" if jpeg else "png"
    return f"data:image/{kind};base64,{base64.b64encode(data.tobytes()).decode()}"


def fit_width(rgb: np.ndarray, width: int) -> np.ndarray:
    """Shrunk to `width` pixels (never enlarged: the SVG scales it; a figure a few hundred pixels wide
    per panel, as matplotlib's were)."""
    if rgb.shape[1] <= width:
        return rgb
    height = max(1, round(rgb.shape[0] * width / rgb.shape[1]))
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


@dataclass
class ColourBar:
    vmin: float
    vmax: float
    colormap: int
    label: str
    extend: str = "neither"  # "max", "both": the colours beyond the scale are clipped to its ends


@dataclass
class Panels:
    """A grid of images (rows x columns, each `panel_width` wide) with titles, a colour bar per row."""
    rows: int
    columns: int
    aspect: float  # height / width of a panel
    panel_width: float = 300
    _images: dict = field(default_factory=dict)
    _bars: dict = field(default_factory=dict)

    def image(self, row: int, column: int, rgb: np.ndarray | None, title: str, jpeg: bool = False,
              pixelated: bool = False) -> None:
        uri = image_uri(fit_width(rgb, int(self.panel_width)), jpeg) if rgb is not None else None
        self._images[row, column] = (uri, title, pixelated)

    def colour_bar(self, row: int, bar: ColourBar) -> None:
        self._bars[row] = bar

    def save(self, path: Path) -> Path:
        gap, title_h, bar_w = 8, 18, (92 if self._bars else 0)
        panel_h = self.panel_width * self.aspect
        width = self.columns * (self.panel_width + gap) + gap + bar_w
        height = self.rows * (panel_h + title_h + gap) + gap + 6  # room for the last bar's arrow
        body = []
        for (row, column), (uri, title, pixelated) in sorted(self._images.items()):
            x = gap + column * (self.panel_width + gap)
            y = gap + row * (panel_h + title_h + gap)
            body.append(_text(x + self.panel_width / 2, y + 12, title, size=11, anchor="middle"))
            if uri is not None:
                style = ' style="image-rendering:pixelated"' if pixelated else ""
                body.append(f'<image x="{x:.1f}" y="{y + title_h:.1f}" width="{self.panel_width:.1f}" '
                            f'height="{panel_h:.1f}" preserveAspectRatio="none"{style} href="{uri}"/>')
        for row, bar in self._bars.items():
            body += _bar(bar, width - bar_w + 4, gap + row * (panel_h + title_h + gap) + title_h, panel_h)
        Path(path).write_text(_document(width, height, body))
        return Path(path)


def _bar(bar: ColourBar, x: float, y: float, height: float) -> list[str]:
    ramp = colour_mapped(np.linspace(1.0, 0.0, 256)[:, None], 0.0, 1.0, bar.colormap)
    out = [f'<image x="{x:.1f}" y="{y:.1f}" width="14" height="{height:.1f}" preserveAspectRatio="none" '
           f'href="{image_uri(ramp)}"/>',
           f'<rect x="{x:.1f}" y="{y:.1f}" width="14" height="{height:.1f}" fill="none" stroke="#000" '
           'stroke-width="0.6"/>']
    if bar.extend in ("max", "both"):
        out.append(_text(x + 7, y - 3, "▲", size=9, anchor="middle"))
    if bar.extend == "both":
        out.append(_text(x + 7, y + height + 10, "▼", size=9, anchor="middle"))
    span = max(bar.vmax - bar.vmin, 1e-12)
    for tick in linear_ticks(bar.vmin, bar.vmax, 5):
        ty = y + height * (1 - (tick - bar.vmin) / span)
        out.append(f'<line x1="{x + 14:.1f}" y1="{ty:.1f}" x2="{x + 18:.1f}" y2="{ty:.1f}" stroke="#000"/>')
        out.append(_text(x + 20, ty + 4, tick_label(tick), size=10))
    lines = bar.label.split("\n")
    for k, line in enumerate(lines):
        out.append(_text(x + 62 + 12 * k, y + height / 2, line, size=10, anchor="middle", rotate=-90))
    return out
