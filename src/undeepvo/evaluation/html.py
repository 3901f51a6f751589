"""Self-contained HTML reports: one file that opens with a double click, with no network.

Everything the page shows is inside it: images as base64 ``data:`` URIs, the video too (up to
:data:`EMBED_VIDEO_MAX_BYTES`; a longer one is linked beside the page), and a small inline
script for the interactive top view (no library, nothing fetched). A Content-Security-Policy
forbids every fetch from the network, so a page that would need one fails loudly rather than
quietly reaching out.

Every number in a table cell carries where it came from, for checking it against the JSON the
same run wrote::

    <td data-source="eval/odom_09.json" data-path="sequences/09/t_rel" data-value="64.71...">64.712</td>

``data-source`` is a JSON file relative to the page (or ``"embedded"``: the page's own
``<script id="result-json">``), ``data-path`` the keys inside it joined by ``/``, and
``data-value`` the number in full (``null`` for NaN).

Builders (each returns an HTML fragment): :func:`metrics_table`, :func:`odometry_sections`,
:func:`turns_section`, :func:`trajectory_figure`, :func:`depth_sections`, :func:`video_section`,
:func:`image_figure`; :func:`page` wraps fragments into a document, :func:`write_page` writes it.
``undeepvo eval odom|depth --html`` use :func:`write_odometry_page` / :func:`write_depth_page`.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from undeepvo import __version__

EMBED_VIDEO_MAX_BYTES = 48 * 2**20  # a longer video is linked beside the page instead
EMBEDDED = "embedded"
TRAJECTORY_PX = 560  # side of the interactive top view's square (CSS scales it to the page)

CSS = """
body{font:15px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f6f7f9;color:#1d232b}
main{max-width:1180px;margin:0 auto;padding:18px 24px 60px}
h1{font-size:26px;margin:10px 0 2px}h2{font-size:20px;margin:34px 0 8px;border-bottom:1px solid #d8dde3}
h3{font-size:16px;margin:20px 0 6px}.sub{color:#5b6673;margin:0 0 14px}
table{border-collapse:collapse;background:#fff;margin:8px 0 14px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d8dde3;padding:4px 10px;text-align:right}th{background:#eef1f4}
td:first-child,th:first-child{text-align:left}caption{text-align:left;color:#5b6673;padding:3px 0;caption-side:top}
.ok{color:#177d2c}.bad{color:#c0262d;font-weight:600}
figure{margin:10px 0 18px;background:#fff;border:1px solid #d8dde3;padding:10px;display:inline-block;max-width:100%;box-sizing:border-box}
figure img,figure video{max-width:100%;height:auto;display:block}figcaption{color:#5b6673;font-size:13px;margin-top:6px}
.traj{max-width:582px}.traj svg{width:100%;max-width:560px;height:auto;display:block;background:#fff;cursor:crosshair}
.traj .controls{display:flex;gap:14px;align-items:center;flex-wrap:wrap;font-size:13px}
.traj input[type=range]{width:320px}.traj output{font-family:ui-monospace,monospace;font-size:12.5px;display:block;margin-top:4px}
pre{background:#fff;border:1px solid #d8dde3;padding:10px;overflow-x:auto;font-size:12.5px}
.row{display:flex;gap:14px;flex-wrap:wrap;align-items:flex-start}
figure.video{display:block}figure.video video{width:100%;background:#000}
figure.strip{width:calc(33% - 10px);min-width:260px}figure.strip img{width:100%}
"""

# The interactive top view: a slider (and the mouse) picks a frame; markers show it on every
# line; a video of the same sequence drives the slider while it plays. Plain DOM, no library.
SCRIPT = """
(() => {
  'use strict';
  for (const fig of document.querySelectorAll('figure.traj')) {
    const data = JSON.parse(fig.querySelector('script[type="application/json"]').textContent);
    const svg = fig.querySelector('svg');
    const slider = fig.querySelector('input[type=range]');
    const out = fig.querySelector('output');
    const lines = Object.keys(data.px);
    const show = (i) => {
      i = Math.max(0, Math.min(data.frames - 1, Math.round(i)));
      slider.value = String(i);
      for (const k of lines) {
        const p = data.px[k][i], m = svg.querySelector(`circle[data-line="${k}"]`);
        m.setAttribute('cx', p[0]); m.setAttribute('cy', p[1]);
      }
      const g = data.m.gt[i], e = data.m[data.compare][i];
      const err = Math.hypot(g[0] - e[0], g[1] - e[1]);
      out.textContent = `frame ${i}: ground truth (${g[0].toFixed(1)}, ${g[1].toFixed(1)}) m, ` +
        `${data.labels[data.compare]} (${e[0].toFixed(1)}, ${e[1].toFixed(1)}) m, distance ${err.toFixed(2)} m`;
    };
    slider.addEventListener('input', () => show(Number(slider.value)));
    svg.addEventListener('mousemove', (ev) => {
      const ctm = svg.getScreenCTM();
      if (!ctm) return;
      const q = new DOMPoint(ev.clientX, ev.clientY).matrixTransform(ctm.inverse());
      let best = 0, bestDist = Infinity;
      for (const k of lines) data.px[k].forEach((p, j) => {
        const d = (p[0] - q.x) ** 2 + (p[1] - q.y) ** 2;
        if (d < bestDist) { bestDist = d; best = j; }
      });
      show(best);
    });
    for (const box of fig.querySelectorAll('input[type=checkbox][data-line]')) {
      box.addEventListener('change', () => {
        for (const el of svg.querySelectorAll(`[data-line="${box.dataset.line}"]`)) el.style.display = box.checked ? '' : 'none';
      });
    }
    const video = document.querySelector(`video[data-sequence="${fig.dataset.sequence}"]`);
    if (video) video.addEventListener('timeupdate', () => show(Math.floor(video.currentTime * Number(video.dataset.fps) + 1e-6)));
    show(0);
  }
})();
"""

CSP = ("default-src 'none'; img-src data:; media-src data: 'self'; style-src 'unsafe-inline'; "
       "script-src 'unsafe-inline'")


# ---------------------------------------------------------------------------------------------
# Small pieces
# ---------------------------------------------------------------------------------------------


def esc(text) -> str:
    return html.escape(str(text), quote=True)


def data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def png_bytes(image: np.ndarray) -> bytes:
    """``(H, W, 3)`` uint8 -> PNG file bytes."""
    from PIL import Image

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def image_figure(image, caption: str = "", alt: str = "", css_class: str = "") -> str:
    """``<figure>`` with an embedded PNG: ``image`` is a PNG path, PNG bytes or an ``(H, W, 3)`` array."""
    if isinstance(image, (str, Path)):
        data = Path(image).read_bytes()
    elif isinstance(image, bytes):
        data = image
    else:
        data = png_bytes(image)
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    kind = f' class="{esc(css_class)}"' if css_class else ""
    return f'<figure{kind}><img alt="{esc(alt or caption)}" src="{data_uri(data, "image/png")}">{cap}</figure>'


@dataclass(frozen=True)
class Num:
    """A number for a table cell and where it came from (see the module docstring)."""

    value: float | int | None
    digits: int = 3
    source: str = ""
    path: str = ""

    def text(self) -> str:
        v = self.value
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return "n/a"
        return f"{v}" if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else f"{v:.{self.digits}f}"

    def td(self) -> str:
        v = self.value
        finite = v is not None and not (isinstance(v, float) and not math.isfinite(v))
        attrs = f' data-value="{esc(repr(float(v)) if finite else "null")}"'
        if self.source:
            attrs += f' data-source="{esc(self.source)}" data-path="{esc(self.path)}"'
        return f"<td{attrs}>{self.text()}</td>"


def lookup(document: dict, path: str):
    """The value at ``path`` (keys joined by ``/``) inside a JSON ``document``."""
    value = document
    for key in path.split("/"):
        value = value[int(key)] if isinstance(value, list) else value[key]
    return value


def cell(value) -> str:
    if isinstance(value, Num):
        return value.td()
    return f"<td>{value}</td>"  # already HTML (escape text with esc())


def metrics_table(header: list[str], rows: list[list], table_id: str = "", caption: str = "") -> str:
    """An HTML table: ``rows`` of cells, each a :class:`Num` or a ready HTML string."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(cell(c) for c in row) + "</tr>" for row in rows)
    ident = f' id="{esc(table_id)}"' if table_id else ""
    cap = f"<caption>{esc(caption)}</caption>" if caption else ""
    return f"<table{ident}>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def page(title: str, parts: list[str], subtitle: str = "", embedded_json: dict | None = None) -> str:
    """A complete HTML document around ``parts`` (fragments, in order)."""
    payload = ""
    if embedded_json is not None:
        from undeepvo.evaluation.report import _json_safe

        text = json.dumps(_json_safe(embedded_json), allow_nan=False).replace("</", "<\\/")
        payload = f'<script type="application/json" id="result-json">{text}</script>'
    sub = f'<p class="sub">{esc(subtitle)}</p>' if subtitle else ""
    return (
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body><main>"
        f"<h1>{esc(title)}</h1>{sub}\n" + "\n".join(parts) + f"\n{payload}"
        f'<p class="sub">written by undeepvo {esc(__version__)}</p></main>'
        f"<script>{SCRIPT}</script></body></html>\n"
    )


def write_page(path, document: str) -> Path:
    """Write ``document`` atomically (a half-written page never replaces a good one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(document, encoding="utf-8")
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------
# Odometry
# ---------------------------------------------------------------------------------------------


def odometry_table(result: dict, source: str, align: str = "se3") -> str:
    """Per-sequence and pooled scores of an :func:`~undeepvo.evaluation.odometry.evaluate_odometry` result."""
    header = ["sequence", "frames", "path (m)", "t_rel (%)", "r_rel (deg/100m)", "ATE none (m)", "ATE se3 (m)",
              "ATE sim3 (m)", "sim3 scale", "RPE trans (m)", "RPE rot (deg)", "segments"]

    def row(label: str, entry: dict, prefix: str) -> list:
        n = lambda key, digits=3: Num(lookup(entry, key), digits, source, f"{prefix}/{key}")  # noqa: E731
        scale_key = "ate/sim3/scale" if "scale" in entry["ate"]["sim3"] else None
        return [esc(label), n("frames"), n("path_length_m", 1), n("t_rel"), n("r_rel"), n("ate/none/rmse"),
                n("ate/se3/rmse"), n("ate/sim3/rmse"), n(scale_key, 4) if scale_key else "n/a",
                n("rpe/trans_rmse_m", 4), n("rpe/rot_rmse_deg", 4), n("segments")]

    rows = [row(name, seq, f"sequences/{name}") for name, seq in result["sequences"].items()]
    if len(result["sequences"]) > 1:
        rows.append(row("pooled", result["pooled"], "pooled"))
    caption = (f"KITTI devkit relative error ({result['precision']}, segments 100-800 m), ATE after each "
               f"alignment, frame-to-frame RPE (RMSE). The headline alignment is {align}.")
    return metrics_table(header, rows, "odometry", caption)


def per_length_table(result: dict, source: str) -> str:
    rows = [[Num(r["length_m"], 0, source, f"pooled/per_length/{i}/length_m"),
             Num(r["t_rel"], 3, source, f"pooled/per_length/{i}/t_rel"),
             Num(r["r_rel"], 3, source, f"pooled/per_length/{i}/r_rel"),
             Num(r["segments"], 0, source, f"pooled/per_length/{i}/segments")]
            for i, r in enumerate(result["pooled"]["per_length"])]
    return metrics_table(["length (m)", "t_rel (%)", "r_rel (deg/100m)", "segments"], rows, "per-length",
                         "relative error per segment length, all sequences pooled")


_DIRECTION_CELL = {"right": '<span class="ok">ok</span>', "missed": '<span class="bad">missed</span>',
                   "wrong": '<span class="bad">wrong way</span>'}


def turns_section(rows: list[dict], name: str, source: str = "", prefix: str = "") -> str:
    """The turns of the GT drive and what the estimate made of each.

    Args:
        rows: :func:`~undeepvo.evaluation.turns.turn_table`'s rows. source, prefix: where they are
            stored (``prefix/<row>/<key>`` inside ``source``); empty when they are not.
    """
    from undeepvo.evaluation.turns import MIN_TURN_DEG, summary_line, turn_summary

    summary = turn_summary(rows)
    title = f"<h3>Turns of sequence {esc(name)}</h3>"
    if not rows:
        return title + f'<p class="sub">no turn of {MIN_TURN_DEG:g} deg or more in the ground truth</p>'

    def n(i: int, key: str, digits: int = 1) -> Num:
        return Num(rows[i][key], digits, source, f"{prefix}/{i}/{key}" if source else "")

    cells = [[f"{r['start_frame']}-{r['end_frame']}", n(i, "frames", 0), n(i, "gt_deg"), n(i, "est_deg"),
              _DIRECTION_CELL[r["direction"]],
              n(i, "size_error_pct")] for i, r in enumerate(rows)]
    caption = (f"{summary_line(summary)}; heading change "
               "in degrees, positive = right turn; size error = 100 (|est| - |GT|) / |GT|")
    return title + metrics_table(["frames", "length", "GT (deg)", "estimate (deg)", "direction", "size error (%)"],
                                 cells, f"turns-{name}", caption)


def trajectory_figure(name: str, gt: np.ndarray, est: np.ndarray, align: str = "se3") -> str:
    """Interactive top view (x right, z up) of GT, the estimate as given and after ``align``.

    Args:
        gt, est: ``(N, 4, 4)`` ``T_w_cam``.

    Returns:
        A ``<figure class="traj">`` with an inline SVG, a frame slider and a readout (see :data:`SCRIPT`).
    """
    from undeepvo.evaluation.odometry import align_positions
    from undeepvo.inference.plots import scale_bar_m

    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    metres = {"gt": gt[:, [0, 2], 3], "est": est[:, [0, 2], 3]}
    labels = {"gt": "ground truth", "est": "estimate as given"}
    colours = {"gt": "#d62728", "est": "#1f77b4", "aligned": "#2ca02c"}
    if align != "none":
        aligned, scale = align_positions(gt, est, align)
        metres["aligned"] = aligned[:, [0, 2]]
        labels["aligned"] = f"estimate, {align} aligned" + (f" (scale {scale:.3f})" if align == "sim3" else "")
    everything = np.concatenate(list(metres.values()))
    low, high = everything.min(0), everything.max(0)
    side = max(float((high - low).max()), 1.0) * 1.08
    centre = (low + high) / 2
    scale_px = TRAJECTORY_PX / side

    def to_px(xz):
        u = (xz[:, 0] - centre[0]) * scale_px + TRAJECTORY_PX / 2
        v = TRAJECTORY_PX / 2 - (xz[:, 1] - centre[1]) * scale_px
        return np.round(np.stack([u, v], 1), 1)

    px = {k: to_px(v) for k, v in metres.items()}
    shapes, boxes = [], []
    for k in metres:
        points = " ".join(f"{u:g},{v:g}" for u, v in px[k])
        dash = ' stroke-dasharray="6 4"' if k == "aligned" else ""
        shapes.append(f'<polyline data-line="{k}" points="{points}" fill="none" stroke="{colours[k]}" '
                      f'stroke-width="2"{dash} vector-effect="non-scaling-stroke"/>')
        boxes.append(f'<label><input type="checkbox" data-line="{k}" checked> '
                     f'<span style="color:{colours[k]}">&#9644;</span> {esc(labels[k])}</label>')
    start = px["gt"][0]
    shapes.append(f'<rect x="{start[0] - 5:g}" y="{start[1] - 5:g}" width="10" height="10" fill="none" stroke="#000"/>')
    for k in metres:
        shapes.append(f'<circle data-line="{k}" r="5" fill="{colours[k]}" stroke="#000" cx="0" cy="0"/>')
    bar_m = scale_bar_m(side)
    bar_px = bar_m * scale_px
    shapes.append(f'<line x1="12" y1="{TRAJECTORY_PX - 14}" x2="{12 + bar_px:.1f}" y2="{TRAJECTORY_PX - 14}" '
                  f'stroke="#000" stroke-width="2"/><text x="{18 + bar_px:.1f}" y="{TRAJECTORY_PX - 10}" '
                  f'font-size="13">{bar_m:g} m</text>')
    data = {"frames": len(gt), "compare": "aligned" if "aligned" in metres else "est", "labels": labels,
            "px": {k: v.tolist() for k, v in px.items()},
            "m": {k: np.round(v, 3).tolist() for k, v in metres.items()}}
    payload = json.dumps(data).replace("</", "<\\/")
    return (
        f'<figure class="traj" data-sequence="{esc(name)}">'
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {TRAJECTORY_PX} {TRAJECTORY_PX}" role="img" '
        f'aria-label="top view of sequence {esc(name)}">'
        f'<rect width="100%" height="100%" fill="#fff"/>{"".join(shapes)}</svg>'
        f'<div class="controls">{"".join(boxes)}</div>'
        '<div class="controls"><label>frame '
        f'<input type="range" min="0" max="{len(gt) - 1}" value="0" step="1"></label></div>'
        f"<output></output><script type=\"application/json\">{payload}</script>"
        f"<figcaption>Sequence {esc(name)}, top view (x right, z forward; metres, equal axes). Drag the slider "
        "or move the mouse over the plot to follow a frame; the square marks the start.</figcaption></figure>"
    )


def odometry_plot_images(gt: dict, est: dict, result: dict, align: str) -> dict[str, bytes]:
    """The PNGs of :func:`~undeepvo.evaluation.plots.save_odometry_plots`, as bytes by file stem."""
    from undeepvo.evaluation.plots import save_odometry_plots

    with tempfile.TemporaryDirectory() as folder:
        return {Path(p).stem: Path(p).read_bytes() for p in save_odometry_plots(gt, est, result, folder, align=align)}


def odometry_sections(result: dict, gt: dict, est: dict, source: str, align: str = "se3",
                      plots: dict[str, bytes] | None = None, heading: str = "Odometry") -> list[str]:
    """Tables, turns, interactive top views and the error-by-length plots of an odometry result.

    Args:
        result: :func:`~undeepvo.evaluation.odometry.evaluate_odometry`'s dict. gt, est: name ->
            ``(N, 4, 4)``. source: where ``result`` is stored (see the module docstring).
        plots: PNG bytes by file stem (``trajectory_NN``, ``errors_NN``, ``errors_pooled``); None
            renders them.
    """
    from undeepvo.evaluation.report import ALIGN_DESCRIPTIONS

    plots = odometry_plot_images(gt, est, result, align) if plots is None else plots
    parts = [f"<h2>{esc(heading)}</h2>", odometry_table(result, source, align), per_length_table(result, source)]
    for name in result["sequences"]:
        parts.append(f"<h3>Sequence {esc(name)}: trajectory</h3>")
        if align != "none":
            parts.append(f'<p class="sub">dashed green: {esc(ALIGN_DESCRIPTIONS.get(align, align))}</p>')
        figures = [trajectory_figure(name, gt[name], est[name], align)]
        if f"trajectory_{name}" in plots:
            figures.append(image_figure(plots[f"trajectory_{name}"], f"sequence {name}, as the devkit plots it"))
        parts.append('<div class="row">' + "".join(figures) + "</div>")
        if name in result.get("turns", {}):  # eval odom stores them; an older result is scored here
            parts.append(turns_section(result["turns"][name], name, source, f"turns/{name}"))
        else:
            from undeepvo.evaluation.turns import turn_table

            parts.append(turns_section(turn_table(gt[name], est[name]), name))
        if f"errors_{name}" in plots:
            parts.append(image_figure(plots[f"errors_{name}"], f"sequence {name}: relative error per segment length"))
    return parts


# ---------------------------------------------------------------------------------------------
# Depth
# ---------------------------------------------------------------------------------------------


def depth_table(result: dict, source: str, label: str = "") -> str:
    """The depth metrics of :func:`~undeepvo.evaluation.depth.evaluate_depth_arrays` with its settings."""
    from undeepvo.evaluation.depth import METRIC_NAMES

    labels = ["Abs Rel", "Sq Rel", "RMSE (m)", "RMSE log", "d<1.25", "d<1.25^2", "d<1.25^3"]
    row = [esc(label or "all"), Num(result["num_images"], 0, source, "num_images")]
    row += [Num(result["metrics"][m], 4, source, f"metrics/{m}") for m in METRIC_NAMES]
    median = result["scaling"]["median_scaling"]
    scaling = "per-image median scaling" if median else "no scaling (metric depth as predicted)"
    caption = (f"GT in ({result['min_depth']:g}, {result['max_depth']:g}] m, "
               f"{'crop ' + result['crop'] if result['crop'] else 'no crop'}, {scaling}; means over images")
    table = metrics_table(["sequence", "images", *labels], [row], f"depth-{label}" if label else "depth", caption)
    if not result.get("bands"):
        return table
    band_rows = [[esc(f"{b['min_m']:g}-{b['max_m']:g}"), Num(100 * b["share"], 1),
                  Num(b["abs_rel"], 4, source, f"bands/{i}/abs_rel"), Num(b["median_ratio"], 3, source, f"bands/{i}/median_ratio")]
                 for i, b in enumerate(result["bands"])]
    bands = metrics_table(["GT distance (m)", "pixels (%)", "Abs Rel", "median pred / GT"], band_rows,
                          f"depth-bands-{label}" if label else "depth-bands",
                          "by GT distance: the valid pixels of all images pooled (below 1: too near)")
    return table + bands


def depth_sections(results: dict[str, dict], sources: dict[str, str], strips: list[tuple[str, object]]) -> list[str]:
    """Depth tables (one per name) and strips ``[(caption, (H, W, 3) uint8 array or PNG bytes), ...]``."""
    parts = ["<h2>Depth</h2>"]
    for name, result in results.items():
        parts.append(depth_table(result, sources[name], name))
    if strips:
        parts.append('<p class="sub">Each strip: the image, the predicted depth, the ground truth; one fixed '
                     "colour scale (log depth, 2 m and nearer bright, 80 m and beyond dark; black: no value).</p>")
        parts.append('<div class="row">' + "".join(image_figure(s, c, css_class="strip") for c, s in strips) + "</div>")
    return parts


def depth_strips(gt_frames, pred_frames, names: list[str], image_dir=None,
                 count: int = 3) -> list[tuple[str, np.ndarray]]:
    """Strips of ``count`` evenly spaced frames: ``[(caption, (H, W, 3) uint8)]``.

    Args:
        gt_frames, pred_frames: sequences of ``(H, W)`` metres, matched by position.
        names: their frame names. image_dir: folder holding ``<name>.png`` (or .jpg) images, or None.
    """
    from undeepvo.data.kitti import read_image
    from undeepvo.inference.plots import depth_strip

    if not len(names):
        return []
    picks = sorted(set(np.linspace(0, len(names) - 1, min(count, len(names))).round().astype(int).tolist()))
    strips = []
    for i in picks:
        image = None
        if image_dir is not None:
            found = sorted(Path(image_dir).glob(f"{names[i]}.*"))
            image = read_image(found[0]) if found else None
        strips.append((f"frame {names[i]}", depth_strip(np.asarray(pred_frames[i]), np.asarray(gt_frames[i]), image)))
    return strips


def images_beside(gt_dir) -> Path | None:
    """``.../image_N`` beside a KITTI ``.../depth_N`` folder, if there is one (the images of that GT)."""
    gt_dir = Path(gt_dir)
    if not gt_dir.name.startswith("depth_"):
        return None
    candidate = gt_dir.parent / f"image_{gt_dir.name.split('_')[-1]}"
    return candidate if candidate.is_dir() else None


def depth_strips_from_files(gt_path, pred_path, resize_pred: bool = False, image_dir=None,
                            count: int = 3) -> list[tuple[str, np.ndarray]]:
    """:func:`depth_strips` of GT and predictions on disk, matched by name as ``eval depth`` matches
    them; images from ``image_dir`` or, by default, :func:`images_beside` the GT."""
    from undeepvo.evaluation.depth import MatchedPredictions, load_depth_frames

    gt = load_depth_frames(gt_path)
    pred = MatchedPredictions(gt, load_depth_frames(pred_path), resize_pred)
    image_dir = image_dir if image_dir is not None else images_beside(gt_path)
    return depth_strips(gt, pred, gt.names, image_dir, count)


# ---------------------------------------------------------------------------------------------
# Video
# ---------------------------------------------------------------------------------------------


def video_section(video_path, page_dir, sequence: str = "", fps: float | None = None, caption: str = "",
                  embed_max_bytes: int = EMBED_VIDEO_MAX_BYTES) -> str:
    """``<video>`` of ``video_path``: embedded up to ``embed_max_bytes``, else linked relative to ``page_dir``.

    ``sequence`` and ``fps`` let the top view of that sequence follow the video as it plays.
    """
    video_path = Path(video_path)
    size = video_path.stat().st_size
    if size <= embed_max_bytes:
        src = data_uri(video_path.read_bytes(), "video/mp4")
        where_from = "embedded in this page"
    else:
        src = esc(Path(os.path.relpath(video_path.resolve(), Path(page_dir).resolve())).as_posix())
        where_from = f"linked: {video_path.name} must stay beside this page"
    attrs = f' data-sequence="{esc(sequence)}"' if sequence else ""
    attrs += f' data-fps="{fps:g}"' if fps else ""
    text = f"{caption} ({where_from})" if caption else f"{size / 1e6:.1f} MB, {where_from}"
    return (f'<figure class="video"><video controls muted loop playsinline preload="auto"{attrs} src="{src}"></video>'
            f"<figcaption>{esc(text)}</figcaption></figure>")


# ---------------------------------------------------------------------------------------------
# The pages of `undeepvo eval odom|depth --html`
# ---------------------------------------------------------------------------------------------


def _source_for(json_path, page_path) -> str:
    if json_path is None:
        return EMBEDDED
    return Path(os.path.relpath(Path(json_path).resolve(), Path(page_path).resolve().parent)).as_posix()


def write_odometry_page(path, result: dict, gt: dict, est: dict, align: str = "se3", json_path=None) -> Path:
    """The page of ``undeepvo eval odom --html``: tables, turns, top views, error plots.

    ``json_path``: the ``--json`` file holding ``result`` (cells point at it), or None (they
    point at the copy embedded in the page).
    """
    source = _source_for(json_path, path)
    names = ", ".join(result["sequences"])
    parts = odometry_sections(result, gt, est, source, align)
    count = len(result["sequences"])
    subtitle = f"sequence{'s' if count > 1 else ''} {names} scored against ground truth"
    return write_page(path, page(f"undeepvo odometry evaluation: {names}", parts, subtitle, embedded_json=result))


def write_depth_page(path, result: dict, strips: list[tuple[str, np.ndarray]], json_path=None) -> Path:
    """The page of ``undeepvo eval depth --html``: the metrics and a few depth strips."""
    source = _source_for(json_path, path)
    parts = depth_sections({"": result}, {"": source}, strips)
    predictions = result.get("pred") or result.get("predictions", "")
    subtitle = f"{result['num_images']} images; GT {result.get('gt', '')}; predictions {predictions}"
    return write_page(path, page("undeepvo depth evaluation", parts, subtitle, embedded_json=result))
