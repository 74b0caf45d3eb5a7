"""``nightloc-run --report report.html``: a self-contained visual report of a run.

Per query: its image, its top-k database images with scores, and, where the query's ground
truth is known, green (within the coarsest benchmark bound, 5 m and 10 deg, of the query's
pose, or within the place tolerance of a place set) or red; then the cumulative distributions
of position and rotation error (inline SVG). Images are embedded as small JPEGs (data URIs),
so the file opens anywhere, offline. An inline script sets ``data-images-ok`` on ``<body>`` to
the number of images the browser decoded (the test reads it through headless Chromium).
"""

from __future__ import annotations

import base64
import html
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.io_utils import atomic_open
from ..core.pose import THRESHOLDS, Pose, pose_errors
from ..core.records import ImageRecord
from ..imaging.images import read_image
from ..imaging.preprocess import resize_max_side
from ..readers.sources import is_bag_frame, read_many

THUMB = 160
JPEG_QUALITY = 80
COARSE = THRESHOLDS[-1]  # (5 m, 10 deg)


@dataclass
class ReportRow:
    """One query of the report."""

    name: str
    path: Path
    condition: str
    topk: list[tuple[ImageRecord, float]]
    pose: Pose | None = None
    gt: ImageRecord | None = None


def thumbnail(path: str | os.PathLike, side: int = THUMB) -> str:
    """A data URI of the image at ``path``, longest side ``side``, as JPEG."""
    return thumbnail_of(read_image(path), str(path), side)


def thumbnail_of(rgb: np.ndarray, where: str = "<array>", side: int = THUMB) -> str:
    """A data URI of RGB pixels, longest side ``side``, as JPEG."""
    img = resize_max_side(rgb, side)
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # pragma: no cover - cv2 encodes any decoded image
        raise OSError(f"{where}: JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def correct(db: ImageRecord, gt: ImageRecord, tolerance: int = 0) -> bool | None:
    """Whether a database image shows the query's place; None when that cannot be told."""
    if gt.place is not None and db.place is not None:
        return abs(db.place - gt.place) <= tolerance
    if gt.pose is not None and db.pose is not None:
        dt, dr = pose_errors(db.pose, gt.pose)
        return dt <= COARSE[0] and dr <= COARSE[1]
    return None


def _svg_cdf(series: dict[str, list[float]], xmax: float, unit: str, title: str) -> str:
    """An inline SVG of the cumulative distribution of each series over ``0..xmax``.

    Errors beyond ``xmax`` (and infinite ones: no pose) are not drawn at the edge: each curve
    ends at ``xmax`` at the true fraction of its queries within ``xmax``, given in its legend.
    """
    w, h, m = 420, 240, 36
    colors = ["#1b7837", "#2166ac", "#b2182b", "#762a83", "#e08214", "#4d4d4d"]
    out = [f'<svg class="cdf" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img">']
    out.append(f'<text x="{w / 2}" y="14" text-anchor="middle" font-size="13">{html.escape(title)}</text>')
    x0, y0, x1, y1 = m, h - m, w - m / 2, m / 2 + 6
    out.append(f'<rect x="{x0}" y="{y1}" width="{x1 - x0}" height="{y0 - y1}" fill="none" stroke="#999"/>')
    for t in (0, 0.5, 1):
        y = y0 - t * (y0 - y1)
        out.append(f'<text x="{x0 - 4}" y="{y + 4}" text-anchor="end" font-size="10">{int(100 * t)}%</text>')
    out.append(f'<text x="{x0}" y="{h - 16}" font-size="10">0</text>')
    out.append(f'<text x="{x1}" y="{h - 16}" text-anchor="end" font-size="10">{xmax:g} {unit}</text>')
    axis = f"{title} ({unit})"
    xm = (x0 + x1) / 2
    out.append(f'<text x="{xm}" y="{h - 4}" text-anchor="middle" font-size="10">{html.escape(axis)}</text>')
    out.append(
        f'<text x="10" y="{(y0 + y1) / 2}" text-anchor="middle" font-size="10" '
        f'transform="rotate(-90 10 {(y0 + y1) / 2})">queries within</text>'
    )
    for i, (label, errs) in enumerate(sorted(series.items())):
        e = np.sort(np.asarray([v for v in errs], dtype=float))
        if not len(e):
            continue
        within = e[np.isfinite(e) & (e <= xmax)]
        pts = [(x0, y0)]
        for j, v in enumerate(within):
            x = x0 + v / xmax * (x1 - x0)
            pts += [(x, y0 - j / len(e) * (y0 - y1)), (x, y0 - (j + 1) / len(e) * (y0 - y1))]
        frac = len(within) / len(e)
        pts.append((x1, y0 - frac * (y0 - y1)))  # flat to the edge at the true fraction
        c = colors[i % len(colors)]
        poly = " ".join(f"{a:.1f},{b:.1f}" for a, b in pts)
        out.append(
            f'<polyline fill="none" stroke="{c}" stroke-width="1.5" points="{poly}" '
            f'data-fraction="{frac:.4f}"/>'
        )
        legend = f"{html.escape(label)} (n={len(e)}, {100 * frac:.0f}% within {xmax:g} {unit})"
        out.append(f'<text x="{x0 + 6}" y="{y1 + 14 + 12 * i}" font-size="10" fill="{c}">{legend}</text>')
    out.append("</svg>")
    return "".join(out)


CSS = """
body{font:13px sans-serif;margin:16px;color:#222}
table{border-collapse:collapse}td{padding:4px;vertical-align:top;white-space:nowrap}
tr.q{border-top:1px solid #ddd}
figure{margin:0 4px;display:inline-block;text-align:center;font-size:11px}
figure img{display:block;border:4px solid #ccc}
figure.ok img{border-color:#1b9e77}figure.bad img{border-color:#d7301f}
.name{max-width:170px;overflow-wrap:normal;word-break:normal;white-space:normal}
"""

SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('img'), ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.body.setAttribute('data-images-ok', String(ok));
  document.body.setAttribute('data-images', String(imgs.length));
});
"""


def _breakable(text: str) -> str:
    """``text`` escaped for HTML with line-break opportunities (``<wbr>``) after ``/``, ``_``
    and ``-`` only: a long image path wraps between its parts, never inside a word."""
    out = html.escape(text)
    for c in "/_-":
        out = out.replace(c, c + "<wbr>")
    return out


def _figure(uri: str, caption: str, state: bool | None, score: float | None = None) -> str:
    """One image with its caption (and, for a database image, its labelled similarity score)."""
    cls = {True: "ok", False: "bad", None: ""}[state]
    scored = "" if score is None else f'<br><span class="score">score {score:.3f}</span>'
    alt = caption if score is None else f"{caption}, score {score:.3f}"
    return (
        f'<figure class="{cls}"><img src="{uri}" alt="{html.escape(alt)}">'
        f'<figcaption class="name">{_breakable(caption)}{scored}</figcaption></figure>'
    )


def write_report(
    path: str | os.PathLike, rows: Sequence[ReportRow], title: str, tolerance: int = 0
) -> dict[str, int]:
    """Write the report atomically; returns counts (queries, images, with ground truth)."""
    body, n_img = [], 0
    pos: dict[str, list[float]] = {}
    rot: dict[str, list[float]] = {}
    with_gt = 0
    # bag frames (path the bag, name the frame): read in one pass per bag
    frames = [(Path(r.path), r.name) for r in rows]
    frames += [(Path(db.path), db.name) for r in rows for db, _ in r.topk]
    thumbs = read_many([s for s in frames if is_bag_frame(*s)], thumbnail_of)

    def thumb(p: Path, name: str) -> str:
        key = (Path(p), name) if (Path(p), name) in thumbs else (Path(p), "")
        if key not in thumbs:
            thumbs[key] = thumbnail(p)
        return thumbs[key]

    for r in rows:
        gt = r.gt
        states = [correct(db, gt, tolerance) if gt is not None else None for db, _ in r.topk]
        q_state = None
        if gt is not None and gt.pose is not None:
            with_gt += 1
            dt_, dr_ = pose_errors(r.pose, gt.pose) if r.pose is not None else (math.inf, math.inf)
            pos.setdefault(gt.condition, []).append(dt_)
            rot.setdefault(gt.condition, []).append(dr_)
            q_state = dt_ <= COARSE[0] and dr_ <= COARSE[1]
        elif gt is not None and states and states[0] is not None:
            with_gt += 1
            q_state = states[0]
        cells = [_figure(thumb(r.path, r.name), f"{r.name} ({r.condition})", q_state)]
        for (db, score), st in zip(r.topk, states, strict=True):
            cells.append(_figure(thumb(db.path, db.name), db.name, st, score))
        n_img += len(cells)
        body.append(f'<tr class="q"><td>{"".join(cells[:1])}</td><td>{"".join(cells[1:])}</td></tr>')
    plots = ""
    if pos:
        plots = (
            "<h2>Cumulative error distributions</h2>"
            + _svg_cdf(pos, 10.0, "m", "position error")
            + _svg_cdf(rot, 20.0, "deg", "rotation error")
        )
    doc = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style><script>{SCRIPT}</script></head><body>"
        f"<h1>{html.escape(title)}</h1>"
        f"<p>{len(rows)} queries; green/red: within (or not) {COARSE[0]:g} m and {COARSE[1]:g} deg of the "
        f"query's ground truth (place sets: its place tolerance), {with_gt} queries with ground truth; "
        "score: the inner product of the query's and the database image's descriptors (cosine "
        "similarity, 1 = identical).</p>"
        f"{plots}<h2>Queries and their top {max((len(r.topk) for r in rows), default=0)} database images</h2>"
        f"<table>{''.join(body)}</table></body></html>"
    )
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(doc)
    return {"queries": len(rows), "images": n_img, "with_gt": with_gt}
