"""rdc eval's figures, written as SVG without a plotting library (rdc.eval.svg): axes, ticks, lines
with gaps, colour maps and the image grid, on cases computed by hand."""

import base64
import re
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from rdc.eval import svg

NS = {"s": "http://www.w3.org/2000/svg"}


def test_ticks_by_hand():
    assert svg.log_ticks(1, 10) == [1, 1.5, 2, 3, 5, 7, 10]
    assert svg.log_ticks(1, 100) == [1, 2, 5, 10, 20, 50, 100]  # 1-1.5-2-3-5-7 would give 13
    assert svg.log_ticks(0.05, 20) == pytest.approx([0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20])
    assert svg.log_ticks(0.04, 0.06) == pytest.approx([0.04, 0.045, 0.05, 0.055, 0.06])  # no 1-2-5 tick inside: linear
    assert svg.linear_ticks(0, 1) == pytest.approx([0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert svg.linear_ticks(3, 47, 5) == pytest.approx([10, 20, 30, 40])


def test_axes_map_values_as_computed_by_hand():
    log = svg.Axis(log=True, lo=1.0, hi=100.0)
    assert log.unit([1, 10, 100]) == pytest.approx([0, 0.5, 1])
    assert np.isnan(log.unit([0.0])[0])  # no place on a log axis
    linear = svg.Axis(lo=-1.0, hi=3.0)
    assert linear.unit([0.0, 1.0]) == pytest.approx([0.25, 0.5])


def test_a_chart_is_valid_svg_with_its_line_split_where_a_bin_is_empty(tmp_path):
    chart = svg.Chart(title="t & <u>", x=svg.Axis("depth (m)", log=True, lo=1, hi=100),
                      y=svg.Axis("error\n(median)", lo=0, hi=1), notes=["a note"])
    colour = chart.line([1, 10, 30, 100], [0.1, np.nan, 0.5, 0.9], "algo", markers=True)
    chart.band([1, 10, 100], [0.0, 0.1, 0.2], [0.2, 0.3, 0.4], colour)
    chart.vline(10)
    root = ET.parse(chart.save(tmp_path / "c.svg")).getroot()  # well-formed, the title escaped
    lines = root.findall(".//s:polyline", NS)
    assert len(lines) == 2  # the missing bin breaks the line
    assert len(root.findall(".//s:circle", NS)) == 3
    texts = [t.text for t in root.iter(f"{{{NS['s']}}}text")]
    assert "t & <u>" in texts and "algo" in texts and "a note" in texts and "error" in texts and "(median)" in texts
    # the plot box and where x = 10 (half way on the log axis) falls in it
    box = [r for r in root.findall(".//s:rect", NS) if r.get("fill") == "none"][0]
    left, width = float(box.get("x")), float(box.get("width"))
    marker = [ln for ln in root.findall(".//s:line", NS) if ln.get("stroke-dasharray")][0]
    assert float(marker.get("x1")) == pytest.approx(left + width / 2, abs=0.1)


def _embedded(href: str) -> np.ndarray:
    data = base64.b64decode(href.split(",", 1)[1])
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]


def test_colour_map_ends_and_missing_values():
    values = np.array([[0.0, 10.0, 20.0, np.nan, 99.0]])
    rgb = svg.colour_mapped(values, 0.0, 20.0, cv2.COLORMAP_TURBO, bad=(1, 2, 3))
    ends = cv2.applyColorMap(np.array([[0, 128, 255]], np.uint8), cv2.COLORMAP_TURBO)[0, :, ::-1]
    assert (rgb[0, 0] == ends[0]).all() and (rgb[0, 1] == ends[1]).all() and (rgb[0, 2] == ends[2]).all()
    assert tuple(rgb[0, 3]) == (1, 2, 3) and (rgb[0, 4] == ends[2]).all()  # beyond the scale: its top colour


def test_panels_embed_each_image_at_most_a_panel_wide(tmp_path):
    panels = svg.Panels(1, 2, aspect=0.5, panel_width=100)
    wide = np.zeros((200, 400, 3), np.uint8)
    wide[:, 200:] = 255
    panels.image(0, 0, wide, "photo")
    panels.image(0, 1, None, "nothing")
    panels.colour_bar(0, svg.ColourBar(0.0, 50.0, cv2.COLORMAP_TURBO, "depth (m)", "both"))
    root = ET.parse(panels.save(tmp_path / "p.svg")).getroot()
    images = root.findall(".//s:image", NS)
    assert len(images) == 2  # the photo and the colour bar's ramp, none for the empty panel
    shrunk = _embedded(images[0].get("href"))
    assert shrunk.shape == (50, 100, 3) and shrunk[:, :40].max() == 0 and shrunk[:, 60:].min() == 255
    labels = [t.text for t in root.iter(f"{{{NS['s']}}}text")]
    assert {"photo", "nothing", "depth (m)", "0", "50"} <= set(labels)
    assert re.fullmatch(r"\d+", root.get("width"))
