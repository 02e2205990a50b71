"""report.html: written from the session's small workspace and loaded in headless Chromium (driven over
the DevTools protocol on a pipe: `--remote-debugging-pipe`, no package needed)."""

import base64
import json
import os
import select
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from rdc.report_html import write_report

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get install -y chromium); "
                             "the page is still written and checked as text by the other tests")
SHOTS = os.environ.get("RDC_REPORT_SHOTS")  # a folder to keep the screenshots in (else the test's tmp_path)
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars")


class Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (fd 3: to it, fd 4: from it; one
    JSON message per NUL-terminated chunk), one page of `width` CSS px. Collects the page's console
    errors and uncaught exceptions in `errors`."""

    def __init__(self, width: int = 1400, height: int = 1000):
        self.profile = tempfile.mkdtemp(prefix="rdc-chromium-")
        to_browser, self._write = os.pipe()
        self._read, from_browser = os.pipe()
        line = f"exec 3<&{to_browser} 4>&{from_browser}; exec \"$0\" \"$@\""
        self.process = subprocess.Popen(["bash", "-c", line, CHROMIUM, *CHROMIUM_FLAGS, "--remote-debugging-pipe",
                                         f"--user-data-dir={self.profile}", "about:blank"],
                                        pass_fds=(to_browser, from_browser), stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL)
        os.close(to_browser)
        os.close(from_browser)
        self._next_id, self._buffer, self.errors, self.events = 0, b"", [], []
        target = self.send("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def _message(self, timeout: float = 60) -> dict:
        while b"\0" not in self._buffer:
            if not select.select([self._read], [], [], timeout)[0]:
                raise TimeoutError(f"Chromium sent nothing for {timeout} s")
            chunk = os.read(self._read, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed its DevTools pipe")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def _note(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        self.events.append(method)
        if method == "Runtime.exceptionThrown":
            self.errors.append(params["exceptionDetails"].get("exception", {}).get("description", str(params)))
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.errors.append(" ".join(str(a.get("value", a.get("description"))) for a in params.get("args", [])))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            self.errors.append(params["entry"].get("text", ""))

    def send(self, method: str, session: str | None = None, **params) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._write, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._message()
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self._note(reply)

    def call(self, method: str, **params) -> dict:
        return self.send(method, self.session, **params)

    def open(self, url: str) -> None:
        """Load `url` (from a blank page: a new #hash of the page shown would not load it again)."""
        for address in ("about:blank", url):
            self.events.clear()
            self.call("Page.navigate", url=address)
            while "Page.loadEventFired" not in self.events:
                self._note(self._message())

    def js(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise AssertionError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path, full_page: bool = False) -> Path:
        params = {"format": "png"}
        if full_page:
            size = self.call("Page.getLayoutMetrics")["cssContentSize"]
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1})
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", **params)["data"]))
        return path

    def close(self) -> None:
        try:
            self.send("Browser.close")
        except (RuntimeError, OSError):
            pass
        self.process.wait(timeout=20)
        os.close(self._read)
        os.close(self._write)
        shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def report_page(synth_small_rendered, tmp_path_factory):
    workspace = Path(synth_small_rendered["workspace"])
    return workspace, write_report(workspace, target=tmp_path_factory.mktemp("report") / "report.html")


@pytest.fixture(scope="module")
def browser(report_page):
    page = Chromium(width=1400, height=1000)
    page.open(report_page[1].as_uri())
    yield page
    page.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    folder = Path(SHOTS) if SHOTS else tmp_path_factory.mktemp("shots")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def test_report_of_an_empty_workspace_says_what_has_not_run(tmp_path):
    from rdc.pipeline import default_steps

    page = write_report(tmp_path).read_text()
    assert f"0 of {len(default_steps())} steps done" in page
    assert "register_lidar has not run" in page and "render_depth has not run" in page
    assert 'id="truth-box"' not in page and 'id="fb-data"' not in page


def test_report_holds_the_workspace_figures(report_page):
    workspace, path = report_page
    page = path.read_text()
    verdict = json.loads((workspace / "registration" / "report.json").read_text())["verdict"]["status"]
    assert f'<span class="verdict {verdict}">{verdict}</span>' in page
    for sequence in ("dslr", "flight_orbit", "flight_pass"):  # the small scene's three sequences
        assert f"<td>{sequence}</td>" in page
        assert f'<div class="headline" data-sequence="{sequence}">' in page
    assert "src=\"http" not in page and "href=\"http" not in page  # self-contained
    assert path.stat().st_size < 20e6


def test_truth_box_holds_the_demo_figures(report_page):
    """The page's truth box: rdc.eval.truth's comparison of the workspace's depth maps with truth/,
    the figures `rdc demo` prints."""
    from rdc.eval.truth import compare_folders

    workspace, path = report_page
    page = path.read_text()
    box = page[page.index('id="truth-box"'):]
    box = box[:box.index('<h2 id="timings"')]
    for sequence, entry in compare_folders(workspace / "depth", workspace.parent / "truth").items():
        row = box[box.index(f"<td>{sequence}</td>"):].split("</tr>")[0]
        assert f"<b>{entry['within_1pct_share']:.2%}</b>" in row and f"{entry['ghost_share']:.3%}" in row
    assert box.count(" mm</td>") == 3  # a pose error per sequence (videos and photos)


def test_evidence_table_has_a_row_per_image(report_page):
    workspace, path = report_page
    page = path.read_text()
    poses = workspace / "registration" / "image_poses.json"
    images = json.loads(poses.read_text())["images"] if poses.is_file() else \
        json.loads((workspace / "registration" / "report.json").read_text())["photos"]
    table = page[page.index('id="evidence-table"'):].split("</table>")[0]
    assert table.count("<tr>") == len(images) + 1  # the header's row and one per image


def test_frames_are_spread_over_every_sequence_within_the_budget(report_page):
    from rdc.report_frames import frames_to_show

    workspace, _ = report_page
    frames = frames_to_show(workspace / "depth", budget=50)
    per_sequence = {s: [f for q, f in frames if q == s] for s, _ in frames}
    assert sorted(per_sequence) == ["dslr", "flight_orbit", "flight_pass"] and len(frames) <= 50
    for sequence, names in per_sequence.items():
        rendered = sorted(p.stem for p in (workspace / "depth" / sequence).glob("*.npy"))
        assert len(names) == min(16, len(rendered)) and names[0] == rendered[0] and names[-1] == rendered[-1]


def dense_workspace(root: Path) -> Path:
    """A one-frame workspace with what render_depth writes for dense ground truth with confidence
    (20 x 16 px, measured on the left half), a synthetic truth beside it: GT within 1 % of the truth
    on 150 pixels, 10 % behind it (ghosts) on 10, none on the 160 of the top rows."""
    import cv2
    import numpy as np

    workspace, folder = root / "workspace", root / "workspace" / "depth" / "pass"
    for sub in ("occlusion", "measured", "confidence"):
        (folder / sub).mkdir(parents=True)
    truth = np.full((16, 20), 10.0, np.float32)
    depth = truth * np.float32(1.005)
    depth[:8] = np.inf
    depth[15, :10] = 11.0  # 10 % behind the true surface
    np.save(folder / "000000.npy", depth)
    np.save(folder / "occlusion" / "000000.npy", truth)
    measured = np.where(np.isfinite(depth) & (np.arange(20) < 10), 255, 0).astype(np.uint8)
    cv2.imwrite(str(folder / "measured" / "000000.png"), measured)
    np.savez(folder / "confidence" / "000000.npz", points=np.where(np.isfinite(depth), 2, 0).astype(np.uint16),
             boundary_distance_px=np.zeros((16, 20), np.float16))
    (workspace / "depth" / "report.json").write_text(json.dumps({"pass": {
        "frames": 1, "density": "dense", "mean_gt_pixel_share": 0.5, "mean_measured_pixel_share": 0.25}}))
    (workspace / "videos" / "pass" / "frames").mkdir(parents=True)
    cv2.imwrite(str(workspace / "videos" / "pass" / "frames" / "000000.jpg"), np.full((32, 40, 3), 128, np.uint8))
    (root / "truth" / "pass").mkdir(parents=True)
    np.save(root / "truth" / "pass" / "000000.npy", truth)
    return workspace


def test_frame_of_dense_ground_truth_shows_every_panel_and_its_errors(tmp_path):
    from rdc.report_frames import frame_panels
    from rdc.report_summary import truth_root

    workspace = dense_workspace(tmp_path)
    frame = frame_panels(workspace, "pass", "000000", truth_root(workspace))
    labels = [p["label"].split(" ")[0] for p in frame["panels"]]
    assert labels == ["photo", "ground", "confidence:", "measured", "occlusion", "error"]
    assert all(p["src"].startswith("data:image/jpeg;base64,") for p in frame["panels"])
    assert frame["figures"] == {"gt_share": 0.5, "measured_share": 0.25, "compared": 160, "within_1pct": 150,
                                "ghost": 10}


def test_headline_of_dense_ground_truth_splits_measured_and_interpolated(tmp_path):
    workspace = dense_workspace(tmp_path)
    page = write_report(workspace).read_text()
    box = page[page.index('<div class="headline" data-sequence="pass">'):].split("</div>")[0]
    assert "<b>50.0 %</b> of the pixels have ground truth (dense); typical: 72-78 %" in box
    assert "<b>50 %</b> of the ground-truth pixels measured" in box and "<b>50 %</b> interpolated" in box
    assert "1 of 1 images have ground truth; 1 localized, 0 interpolated, 0 not registered" in box
    truth = page[page.index('id="truth-box"'):]
    assert "computed from" in truth and "<b>93.75%</b>" in truth  # 150 of the 160 GT pixels within 1 %


def test_truth_box_reads_the_demo_report_when_there_is_one(tmp_path):
    workspace = dense_workspace(tmp_path)
    figures = {"frames": 1, "gt_share": 0.5, "within_1pct_share": 0.9986, "ghost_share": 0.0001,
               "over_empty_share": 0.0002}
    poses = {"frames": 1, "localized": 1, "median_center_error_mm": 4.2, "median_rotation_error_deg": 0.031}
    (tmp_path / "demo_report.json").write_text(json.dumps({"ground_truth": {"pass": figures}, "poses": {"pass": poses}}))
    truth = write_report(workspace).read_text().split('id="truth-box"')[1]
    assert "(rdc demo)" in truth and "<b>99.86%</b>" in truth and "4.2 mm" in truth and "0.031 deg" in truth


@needs_chromium
def test_page_loads_with_every_image_and_no_console_error(browser, report_page, shots):
    body = browser.js("({images: +document.body.dataset.images, broken: +document.body.dataset.broken})")
    # top view, registration report, 3 registration overlays, 2 trajectories, 2 GT overlays x 3 sequences
    assert body["images"] >= 12 and body["broken"] == 0
    assert browser.js("!!document.getElementById('truth-box') && document.querySelectorAll('#truth-box tr').length") == 5
    assert browser.js("document.querySelectorAll('.headline').length") == 3
    browser.screenshot(shots / "1_headline_and_truth.png")
    assert (shots / "1_headline_and_truth.png").stat().st_size > 50_000
    assert browser.errors == []


@needs_chromium
def test_no_table_overflows_at_1400_px(browser):
    assert browser.js("innerWidth") == 1400
    tables = browser.js("""[...document.querySelectorAll('table')].map(t => {const box = t.parentElement,
        page = document.body.getBoundingClientRect(), pad = parseFloat(getComputedStyle(document.body).paddingRight);
        return {scrolls: box.classList.contains('scroll') && getComputedStyle(box).overflowX == 'auto',
                inside: box.getBoundingClientRect().right <= page.right - pad + 0.5,
                reachable: box.scrollWidth <= box.clientWidth || box.scrollWidth == t.scrollWidth}})""")
    assert len(tables) >= 5
    assert all(t["scrolls"] and t["inside"] and t["reachable"] for t in tables), tables
    assert browser.js("document.documentElement.scrollWidth") <= 1400  # nothing sticks out of the page


@needs_chromium
def test_every_figure_opens_at_full_size(browser, shots):
    opened = browser.js("""(async () => {const out = [], box = document.getElementById('lightbox'),
        big = document.getElementById('lightbox-img');
        for (const img of document.querySelectorAll('img.zoom')) {
            img.click(); await big.decode();
            out.push({alt: img.alt, open: box.open, same: big.src == img.src, natural: img.naturalWidth,
                      shown: Math.round(big.getBoundingClientRect().width)});
            box.close();}
        return out;})()""")
    # the figures (top view, registration, overlays, trajectories, GT overlays) and the frame's panels
    assert len(opened) >= 12 and any("ground truth" in o["alt"] for o in opened)
    assert all(o["open"] and o["same"] and o["natural"] > 0 and o["shown"] == o["natural"] for o in opened), opened
    browser.js("(async () => {const img = [...document.querySelectorAll('img.zoom')].find(i => "
               "i.alt == 'registration/report.png'); img.click(); await document.getElementById('lightbox-img').decode();})()")
    browser.screenshot(shots / "2_figure_full_size.png")
    browser.js("document.getElementById('lightbox-img').click()")  # a click on it closes it
    assert browser.js("document.getElementById('lightbox').open") is False
    assert browser.errors == []


@needs_chromium
def test_frame_browser_switches_frames(browser, report_page, shots):
    frames = browser.js("JSON.parse(document.getElementById('fb-data').textContent)"
                        ".map(f => [f.sequence + '/' + f.frame, f.panels[0].src.length, f.panels.length])")
    shown = "document.getElementById('browser').dataset.shown"
    first_panel = "document.querySelector('#fb-panels img').src.length"
    assert browser.js(shown) == frames[0][0]
    browser.js("document.getElementById('fb-next').click()")
    assert browser.js(shown) == frames[1][0] and browser.js(first_panel) == frames[1][1]
    last = len(frames) - 1
    browser.js(f"const s = document.getElementById('fb-select'); s.value = {last}; s.dispatchEvent(new Event('change'))")
    assert browser.js(shown) == frames[last][0]
    assert browser.js("document.querySelectorAll('#fb-panels figure').length") == frames[last][2] == 4  # photo, GT, occlusion, error vs truth
    browser.open(report_page[1].as_uri() + "#frame=20")
    assert browser.js(shown) == frames[20][0]
    browser.js("document.getElementById('frames').scrollIntoView()")
    browser.js("Promise.all([...document.querySelectorAll('#fb-panels img')].map(i => i.decode()))")
    browser.screenshot(shots / "3_frame_browser.png")
    assert browser.errors == []


@needs_chromium
def test_evidence_table_sorts_on_a_click(browser, shots):
    column = browser.js("[...document.querySelectorAll('#evidence-table th')].findIndex(h => h.textContent == 'inliers')")
    assert column > 0
    values = f"[...document.querySelectorAll('#evidence-table tbody tr')].map(r => +r.cells[{column}].dataset.v)"
    header = f"document.querySelectorAll('#evidence-table th')[{column}]"
    browser.js(f"{header}.click()")
    ascending = browser.js(values)
    assert ascending == sorted(ascending) and ascending[0] < ascending[-1]
    browser.js(f"{header}.click()")
    assert browser.js(values) == sorted(ascending, reverse=True)
    browser.js("document.getElementById('evidence').scrollIntoView()")
    browser.screenshot(shots / "4_evidence_sorted.png")
    assert browser.errors == []
