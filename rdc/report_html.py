"""`<workspace>/report.html`: one self-contained page (images inlined, no script from elsewhere) of a
workspace: step timings, the sampling top view, the registration report and its verdict, the
trajectories, the ground-truth coverage per sequence with a few overlays, and the evaluation summary
when there is one. `rdc run` writes it at the end, `rdc report` on demand; it shows whatever steps
have run so far, and says which have not.
"""

from __future__ import annotations

import base64
import html
import json
import re
import time
from pathlib import Path

import numpy as np

from rdc.log import human

FILE = "report.html"
WIDE_TABLE = 8  # columns from which a table is set smaller
OVERLAYS_PER_SEQUENCE = 2
COVERAGE_FRAMES = 12  # frames sampled per sequence for the coverage figure

STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1180px;padding:0 24px 48px;color:#1d2430}
h1{font-size:26px;margin:24px 0 4px} h2{font-size:20px;margin:32px 0 8px;border-bottom:1px solid #dde2ea;padding-bottom:4px}
h3{font-size:16px;margin:4px 0 6px}
.meta{color:#5a6576;font-size:13px} table{border-collapse:collapse;font-size:14px;margin:0}
.scroll{overflow-x:auto;max-width:100%;margin:8px 0}
td,th{padding:4px 10px;border-bottom:1px solid #e6e9ef;text-align:left;vertical-align:top} th{background:#f4f6f9}
td.num{text-align:right;font-variant-numeric:tabular-nums} .bar{background:#4c78a8;height:10px;border-radius:2px}
img{max-width:min(100%,760px);border:1px solid #dde2ea;border-radius:4px} figure{margin:8px 0 16px} figcaption{font-size:13px;color:#5a6576}
img.zoom{cursor:zoom-in}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(360px,1fr));gap:12px} .grid img{max-width:100%}
td.barcell{width:180px} .wide img{max-width:100%}
.verdict{display:inline-block;padding:2px 10px;border-radius:12px;font-weight:600;color:#fff;font-size:13px}
.strong{background:#2e8b57} .weak{background:#d2691e} .unverified,.missing{background:#8a8f98}
.note{color:#5a6576;font-style:italic} .half{display:inline-block;width:49%;vertical-align:top} .half img{max-width:100%}
code{font-size:13px;background:#f4f6f9;padding:0 3px} nav a{margin-right:12px;font-size:14px}
.headlines{display:grid;grid-template-columns:repeat(auto-fill,minmax(360px,1fr));gap:12px}
.headline,.truth{border:1px solid #dde2ea;border-radius:6px;padding:10px 14px;background:#fafbfc}
.headline ul{margin:0;padding-left:18px;font-size:14px} .headline li{margin:3px 0}
.truth{border-color:#2e8b57}
table.sortable th{cursor:pointer;vertical-align:bottom} table.sortable th::after{content:" \\2195";color:#9aa3b0}
#lightbox{max-width:96vw;max-height:96vh;padding:8px;border:0;border-radius:6px;overflow:auto}
#lightbox img{max-width:none;max-height:none;border:0;cursor:zoom-out;display:block} #lightbox::backdrop{background:rgba(0,0,0,.7)}
#lightbox p{margin:4px 0 0;font-size:13px;color:#5a6576}
.picker{display:flex;gap:8px;align-items:center;margin:8px 0} .picker select{font-size:14px;padding:2px 4px}
.panels{display:grid;grid-template-columns:repeat(auto-fill,minmax(260px,1fr));gap:8px} .panels figure{margin:0}
.panels img{max-width:100%}
table.compact{font-size:13px} table.compact td,table.compact th{padding:3px 6px}
.tall{max-height:560px;overflow-y:auto} .tall thead th{position:sticky;top:0;z-index:1}
#evidence-table td.reason{min-width:240px;font-size:13px}
"""

# The page's own script (no other): a click on a figure opens it at full size in a <dialog>, a click on
# a sortable table's header sorts its rows, the frame browser shows the frame picked (also from the URL
# hash #frame=N). It marks on the body how many images decoded, for a headless browser to check
# (tests/test_report_html.py).
SCRIPT = """
function rdcOpen(img){var box=document.getElementById('lightbox'),big=document.getElementById('lightbox-img');
big.src=img.src;document.getElementById('lightbox-caption').textContent=img.alt;if(!box.open)box.showModal();}
function rdcSortBy(th){var table=th.closest('table'),body=table.tBodies[0],col=th.cellIndex;
var up=th.dataset.dir!=='up';[].forEach.call(th.parentNode.cells,function(c){delete c.dataset.dir;});th.dataset.dir=up?'up':'down';
var rows=[].slice.call(body.rows),key=function(r){var c=r.cells[col],v=c.dataset.v!==undefined?c.dataset.v:c.textContent;
var n=parseFloat(v);return isNaN(n)||!/^\\s*[-+]?[0-9.]/.test(v)?v.toLowerCase():n;};
rows.sort(function(a,b){var x=key(a),y=key(b);if(typeof x!==typeof y){x=String(x);y=String(y);}return (x<y?-1:x>y?1:0)*(up?1:-1);});
rows.forEach(function(r){body.appendChild(r);});}
function rdcBrowser(){var data=document.getElementById('fb-data');if(!data)return;var frames=JSON.parse(data.textContent);
var select=document.getElementById('fb-select'),panels=document.getElementById('fb-panels'),browser=document.getElementById('browser');
frames.forEach(function(f,i){var o=document.createElement('option');o.value=i;o.textContent=f.sequence+' / '+f.frame;select.appendChild(o);});
function show(i){i=Math.max(0,Math.min(frames.length-1,i));var f=frames[i];select.value=i;panels.textContent='';
f.panels.forEach(function(p){var fig=document.createElement('figure'),img=document.createElement('img'),cap=document.createElement('figcaption');
img.src=p.src;img.alt=f.sequence+'/'+f.frame+': '+p.label;img.className='zoom';cap.textContent=p.label;fig.appendChild(img);fig.appendChild(cap);panels.appendChild(fig);});
var g=f.figures,t=(100*g.gt_share).toFixed(1)+' % GT pixels';if(g.measured_share!==undefined)t+=', '+(100*g.measured_share).toFixed(1)+' % measured';
if(g.compared)t+=', '+(100*g.within_1pct/g.compared).toFixed(2)+' % within 1 % of the truth, '+g.ghost+' ghost pixels';
document.getElementById('fb-figures').textContent=t+'; depth colours '+f.near_m.toFixed(1)+' to '+f.far_m.toFixed(1)+' m';
browser.dataset.shown=f.sequence+'/'+f.frame;browser.dataset.index=i;browser.dataset.panels=f.panels.length;}
rdcShowFrame=show;select.addEventListener('change',function(){show(+select.value);});
document.getElementById('fb-prev').addEventListener('click',function(){show(+select.value-1);});
document.getElementById('fb-next').addEventListener('click',function(){show(+select.value+1);});
document.addEventListener('keydown',function(e){if(document.getElementById('lightbox').open||e.target.tagName==='SELECT')return;
if(e.key==='ArrowRight')show(+select.value+1);if(e.key==='ArrowLeft')show(+select.value-1);});
var m=/frame=(\\d+)/.exec(location.hash);show(m?+m[1]:0);}
var rdcShowFrame=null;
document.addEventListener('click',function(e){var t=e.target;
if(t.id==='lightbox-img'||t.id==='lightbox'){document.getElementById('lightbox').close();return;}
if(t.tagName==='IMG'&&t.classList.contains('zoom'))rdcOpen(t);
if(t.tagName==='TH'&&t.closest('table.sortable'))rdcSortBy(t);});
window.addEventListener('load',function(){var i=[].slice.call(document.images).filter(function(x){return x.id!=='lightbox-img';});
document.body.dataset.images=i.length;document.body.dataset.broken=i.filter(function(x){return !x.naturalWidth}).length;rdcBrowser();});
"""

LIGHTBOX = ('<dialog id="lightbox"><img id="lightbox-img" alt=""><p id="lightbox-caption"></p></dialog>')


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _esc(value) -> str:
    return html.escape(str(value))


def data_uri(path: Path) -> str | None:
    if not path.is_file():
        return None
    kinds = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}
    kind = kinds.get(path.suffix.lower(), "image/png")
    return f"data:{kind};base64,{base64.b64encode(path.read_bytes()).decode()}"


def _figure(uri: str | None, caption: str) -> str:
    if uri is None:
        return f'<p class="note">{_esc(caption)}: not written yet</p>'
    return (f'<figure><img class="zoom" src="{uri}" alt="{_esc(caption)}" title="click: full size">'
            f"<figcaption>{_esc(caption)}</figcaption></figure>")


def _cell(index: int, value, numeric: set[int]) -> str:
    if index in numeric:
        return f'<td class="num">{value}</td>'
    if str(value).startswith('<div class="bar"'):
        return f'<td class="barcell">{value}</td>'
    return f"<td>{value}</td>"


def _table(header: list[str], rows: list[list], numeric: set[int] = frozenset(), sortable: bool = False) -> str:
    """A table in a box that scrolls sideways when the table is wider than the page."""
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(_cell(i, c, numeric) for i, c in enumerate(row)) + "</tr>" for row in rows)
    classes = " ".join(c for c, wanted in (("sortable", sortable), ("compact", len(header) > WIDE_TABLE)) if wanted)
    kind = f' class="{classes}"' if classes else ""
    return f'<div class="scroll"><table{kind}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


# --- sections ------------------------------------------------------------------------------------
def manifests(workspace: Path) -> dict[str, dict]:
    from rdc.pipeline import default_steps

    found = {}
    for step in default_steps():
        manifest = _read_json(workspace / ".rdc" / f"{step.name}.json")
        found[step.name] = manifest
    return found


def _report_summary(report: dict, limit: int = 4) -> str:
    plain = {k: v for k, v in report.items() if isinstance(v, (int, float, str, bool)) and not isinstance(v, bool)}
    return _esc(human(dict(list(plain.items())[:limit])))


def timings_section(steps: dict[str, dict]) -> str:
    longest = max((m["wall_s"] for m in steps.values() if m), default=1.0) or 1.0
    rows = []
    for name, manifest in steps.items():
        if manifest is None:
            rows.append([_esc(name), '<span class="note">not run</span>', "", "", ""])
            continue
        width = 100 * manifest["wall_s"] / longest
        rows.append([_esc(name), _esc(manifest.get("started", "")), _esc(_seconds(manifest["wall_s"])),
                     f'<div class="bar" style="width:{width:.0f}%;min-width:2px"></div>',
                     _report_summary(manifest.get("report", {}))])
    total = sum(m["wall_s"] for m in steps.values() if m)
    return (f'<h2 id="timings">Steps</h2><p>{sum(1 for m in steps.values() if m)} of {len(steps)} steps done, '
            f"{_esc(_seconds(total))} in all.</p>" + _table(["step", "started", "wall time", "", "figures"], rows, {2}))


def _seconds(value: float) -> str:
    minutes, seconds = divmod(value, 60)
    return f"{int(minutes)} min {seconds:02.0f} s" if minutes else f"{value:.1f} s"


def sampling_section(workspace: Path) -> str:
    return ('<h2 id="sampling">Frame sampling</h2>'
            + _figure(data_uri(workspace / "sampling" / "top_view.png"), "sampling/top_view.png: the frames chosen for the SfM"))


def verdict_badge(status: str) -> str:
    return f'<span class="verdict {_esc(status)}">{_esc(status)}</span>'


def registration_section(workspace: Path) -> str:
    folder = workspace / "registration"
    if not (folder / "report.json").is_file() and (workspace / "registration.rejected" / "report.json").is_file():
        folder = workspace / "registration.rejected"
    report = _read_json(folder / "report.json")
    if report is None:
        return '<h2 id="registration">Registration</h2><p class="note">register_lidar has not run.</p>'
    verdict = report.get("verdict", {})
    rows = [[_esc(k), _esc(human(report[k]))] for k in
            ("method", "refinement_chosen", "scale", "residual_median_m", "residual_p90_m",
             "overlap_model_in_lidar", "overlap_lidar_near_model", "photos_checked") if k in report]
    rows += [[_esc(f"verdict: {k}"), _esc(human(verdict[k]))] for k in
             ("photos_with_evidence", "photos_confirmed", "median_error_px") if k in verdict]
    reasons = "".join(f"<li>{_esc(r)}</li>" for r in verdict.get("reasons", []))
    uncovered = "".join(f"<li>{_esc(u if isinstance(u, str) else human(u))}</li>" for u in report.get("uncovered_areas", [])[:8])
    overlays = sorted((folder / "overlays").glob("*.jpg"))
    return (f'<h2 id="registration">Registration {verdict_badge(verdict.get("status", "missing"))}</h2>'
            f"<p>{_esc(folder.name)}/report.json" + (" (rejected: the run stopped here)" if folder.name.endswith("rejected") else "")
            + "</p>" + _table(["", "value"], rows, {1})
            + (f"<p>Why:</p><ul>{reasons}</ul>" if reasons else "")
            + (f"<p>Seen by the cameras, not scanned:</p><ul>{uncovered}</ul>" if uncovered else "")
            + '<div class="wide">' + _figure(data_uri(folder / "report.png"), "registration/report.png") + "</div>"
            + '<div class="grid">' + "".join(_figure(data_uri(p), f"overlays/{p.name}: photo | scan render | blend")
                                             for p in overlays) + "</div>")


EVIDENCE_SKIPPED = ("name", "photo", "cam_from_lidar")  # the row's label, and a matrix


def _evidence_value(value) -> tuple[str, str]:
    """(shown text, sort key) of one image's figure."""
    if isinstance(value, bool):
        return ("yes" if value else "no"), str(int(value))
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}", repr(value)
    if value is None:
        return "", ""
    return _esc(value), _esc(value)


def _evidence_cell(column: str, value) -> str:
    text, key = _evidence_value(value)
    if key and key[0] in "-0123456789":
        return f'<td class="num" data-v="{key}">{text}</td>'
    return f'<td class="{_esc(column)}">{text}</td>'


def evidence_section(workspace: Path) -> str:
    """register_lidar's evidence per image (image_poses.json, else report.json's photo rows): a table
    sorted by a click on a header."""
    from rdc.report_summary import image_statuses

    images = image_statuses(workspace)
    if not images:
        return ""
    columns = [k for k in dict.fromkeys(k for entry in images.values() for k in entry) if k not in EVIDENCE_SKIPPED]
    source = "image_poses.json" if (workspace / "registration" / "image_poses.json").is_file() else "report.json (photos)"
    rows = []
    for name, entry in images.items():
        rows.append(f'<tr><td title="{_esc(name)}">{_esc(_short_image_name(name))}</td>'
                    + "".join(_evidence_cell(c, entry.get(c)) for c in columns) + "</tr>")
    confirmed = sum(1 for e in images.values() if e.get("status") == "confirmed")
    head = "".join(f'<th title="{_esc(h)}">{_esc(h.replace("_", " "))}</th>' for h in ["image", *columns])
    return (f'<h2 id="evidence">Registration evidence per image</h2><p>registration/{source}: {confirmed} of '
            f"{len(images)} images confirmed against the scan; click a header to sort.</p>"
            f'<div class="scroll tall"><table class="sortable" id="evidence-table"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table></div>")


def _short_image_name(name: str) -> str:
    """`videos/<video>/frames/000012.jpg` and `pictures/<group>/IMG_1.jpg` as `<video>/000012`, `<group>/IMG_1`."""
    parts = Path(name).with_suffix("").parts
    kept = [p for p in parts[1:] if p != "frames"] if parts and parts[0] in ("videos", "pictures") else parts
    return "/".join(kept) or name


def trajectories_section(workspace: Path) -> str:
    plots = sorted((workspace / "trajectories").glob("*/trajectory.png"))
    if not plots:
        return '<h2 id="trajectories">Trajectories</h2><p class="note">filter_trajectories has not run.</p>'
    return ('<h2 id="trajectories">Trajectories</h2><div class="grid">'
            + "".join(_figure(data_uri(p), f"{p.parent.name}: outliers and interpolated frames") for p in plots) + "</div>")


def coverage(depth_dir: Path, frames: int = COVERAGE_FRAMES) -> dict:
    """Share of pixels with ground truth over an even sample of a sequence's depth maps."""
    names = sorted(depth_dir.glob("*.npy"))
    picked = names[:: max(1, len(names) // frames)][:frames]
    shares = [float(np.mean(np.isfinite(d) & (d > 0))) for d in (np.load(p) for p in picked)]
    return {"frames": len(names), "mean": float(np.mean(shares)) if shares else 0.0,
            "min": float(np.min(shares)) if shares else 0.0, "max": float(np.max(shares)) if shares else 0.0}


def overlay_png(image_path: Path, depth: np.ndarray) -> str | None:
    """The image with its ground truth (inverse depth, rainbow) blended on it, as a JPEG data URI."""
    import cv2

    from rdc.io.visualize import colorize, read_rgb

    try:
        rgb = read_rgb(image_path)
    except FileNotFoundError:
        return None
    rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if not len(valid):
        return None
    near, far = np.quantile(valid, [0.02, 0.98])
    gt = colorize(depth, float(near), float(max(far, near * 1.5)), cv2.COLORMAP_RAINBOW, dilate_px=1)
    blend = np.where(gt.any(axis=2, keepdims=True), (0.35 * rgb + 0.65 * gt).astype(np.uint8), rgb)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(np.hstack([rgb, blend]), cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 88])
    return f"data:image/jpeg;base64,{base64.b64encode(jpeg.tobytes()).decode()}" if ok else None


def _frame_images(workspace: Path, sequence: str) -> dict[str, Path]:
    """frame name -> image of a sequence (a video's extracted frames or a photo group's links)."""
    for folder in (workspace / "videos" / sequence / "frames", workspace / "pictures" / sequence):
        if folder.is_dir():
            return {p.stem: p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".tif")}
    return {}


def ground_truth_section(workspace: Path) -> str:
    sequences = sorted(p for p in (workspace / "depth").glob("*") if p.is_dir())
    if not sequences:
        return '<h2 id="groundtruth">Ground truth</h2><p class="note">render_depth has not run.</p>'
    rows, figures = [], []
    for folder in sequences:
        stats = coverage(folder)
        rows.append([_esc(folder.name), human(stats["frames"]), f"{100 * stats['mean']:.1f} %",
                     f"{100 * stats['min']:.1f} - {100 * stats['max']:.1f} %"])
        images = _frame_images(workspace, folder.name)
        depth_files = sorted(folder.glob("*.npy"))
        for path in depth_files[:: max(1, len(depth_files) // OVERLAYS_PER_SEQUENCE)][:OVERLAYS_PER_SEQUENCE]:
            uri = overlay_png(images[path.stem], np.load(path)) if path.stem in images else None
            if uri:
                figures.append(_figure(uri, f"{folder.name}/{path.stem}: image | ground truth on it (inverse depth: near violet, far red)"))
    return ('<h2 id="groundtruth">Ground truth</h2><p>Share of pixels with ground truth, over '
            f"{COVERAGE_FRAMES} frames spread over each sequence.</p>"
            + _table(["sequence", "frames", "pixels with GT (mean)", "range"], rows, {1, 2, 3})
            + '<div class="grid">' + "".join(figures) + "</div>")


def _inline(text: str) -> str:
    """**bold** and `code` of a markdown line, escaped."""
    text = _esc(text)
    text = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", text)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", text)


def markdown_table(text: str, folder: Path | None = None) -> str:
    """The headings, pipe tables, paragraphs and images of an rdc eval summary.md as HTML (what it
    uses, nothing more); images are inlined from `folder`."""
    out, table = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-: ") for c in cells):
                table.append(cells)
            continue
        if table:
            out.append(_table(table[0], [[_inline(c) for c in row] for row in table[1:]], set(range(1, len(table[0])))))
            table = []
        image = re.match(r"!\[(.*?)\]\((.+?)\)", line.strip())
        if image and folder is not None:
            out.append('<div class="half">' + _figure(data_uri(folder / image.group(2)), image.group(1) or image.group(2))
                       + "</div>")
        elif line.startswith("#"):
            out.append(f"<h3>{_inline(line.lstrip('#').strip())}</h3>")
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
    return "".join(out)


def eval_section(workspace: Path, eval_dirs: list[Path]) -> str:
    subset = _read_json(workspace / "eval_subset" / "report.json")
    parts = []
    if subset:
        parts.append(f"<p>eval_subset: {_esc(human({k: v for k, v in subset.items() if not isinstance(v, (dict, list))}))}</p>")
    summary = next((d / "summary.md" for d in eval_dirs if (d / "summary.md").is_file()), None)
    if summary is not None:
        parts.append(f"<p>{_esc(summary)}</p>" + markdown_table(summary.read_text(), summary.parent))
    if not parts:
        return ""
    return '<h2 id="eval">Evaluation</h2>' + "".join(parts)


def render(workspace: Path, eval_dirs: list[Path] = (), title: str | None = None) -> str:
    workspace = Path(workspace)
    from rdc.report_frames import browser_section
    from rdc.report_summary import headline_section, truth_root, truth_section

    steps = manifests(workspace)
    sections = [headline_section(workspace), truth_section(workspace), timings_section(steps),
                sampling_section(workspace), registration_section(workspace), evidence_section(workspace),
                trajectories_section(workspace), ground_truth_section(workspace),
                browser_section(workspace, truth_root(workspace)), eval_section(workspace, list(eval_dirs))]
    anchors = re.findall(r'<h2 id="(\w+)">([^<]*)', "".join(sections))
    nav = "".join(f'<a href="#{anchor}">{_esc(_nav_label(label))}</a>' for anchor, label in anchors)
    heading = _esc(title or f"rdc report: {workspace}")
    return (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{heading}</title>"
            f"<style>{STYLE}</style><script>{SCRIPT}</script></head><body><h1>{heading}</h1>"
            f'<p class="meta">written {time.strftime("%Y-%m-%d %H:%M:%S")} by rdc {_esc(_version())}</p>'
            f"<nav>{nav}</nav>{''.join(sections)}{LIGHTBOX}</body></html>")


def _nav_label(heading: str) -> str:
    return heading.strip().split(" per ")[0].lower()


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("rdc")
    except metadata.PackageNotFoundError:
        return "unknown"


def default_eval_dirs(workspace: Path) -> list[Path]:
    """Where an evaluation's summary.md usually is: `rdc demo`'s report/ beside the workspace."""
    return [workspace / "report", workspace.parent / "report"]


def write_report(workspace: Path, eval_dirs: list[Path] | None = None, target: Path | None = None) -> Path:
    """Write the page (default `<workspace>/report.html`) and return its path."""
    workspace = Path(workspace)
    target = Path(target) if target else workspace / FILE
    text = render(workspace, default_eval_dirs(workspace) if eval_dirs is None else eval_dirs)
    tmp = target.with_name(f".tmp-{target.name}")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(target)
    return target
