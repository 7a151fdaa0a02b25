"""A self-contained HTML quality report of a capture (figures embedded, no external files).

Sections: summary (frames, views, height, floor, timings per stage), per-view reprojection
error (median, 90th percentile, frames seen), per-frame confidence and error plots with the
unreliable frames (< 0.5) shaded, a top view of the cameras and the body's path, time offsets,
warnings, and — when the footage is found — one overlay still per camera.
"""

from __future__ import annotations

import base64
import html
import io
import os
from pathlib import Path

import numpy as np

from holocap.atomic import write_text_atomic
from .capture_files import load_capture

UNRELIABLE = 0.5


def _png(figure) -> str:
    stream = io.BytesIO()
    figure.savefig(stream, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(stream.getvalue()).decode("ascii")


def _jpeg(image_bgr: np.ndarray) -> str:
    import cv2

    ok, data = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return base64.b64encode(data.tobytes()).decode("ascii")


def _figures(capture) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = capture.timestamps - capture.timestamps[0]
    low = capture.frame_confidence < UNRELIABLE
    figures = {}
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    top.plot(times, capture.frame_confidence, color="tab:green")
    top.axhline(UNRELIABLE, color="grey", lw=0.8, ls="--")
    top.set_ylim(0, 1.02)
    top.set_ylabel("confidence")
    for c, name in enumerate(capture.cameras.names):
        bottom.plot(times, capture.reprojection_error_px[:, c], label=name)
    bottom.set_ylabel("reprojection error (px)")
    bottom.set_xlabel("time (s)")
    bottom.legend(fontsize=8, ncol=min(4, len(capture.cameras.names)))
    for axis in (top, bottom):
        for f in np.flatnonzero(low):
            axis.axvspan(times[f] - 0.5 * _step(times), times[f] + 0.5 * _step(times), color="red", alpha=0.12, lw=0)
    figures["quality"] = _png(figure)
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(5, 5))
    R, t = capture.cameras.R.double().numpy(), capture.cameras.t.double().numpy()
    centres = -np.einsum("cji,cj->ci", R, t)
    forward = R[:, 2]
    path = capture.params.transl.detach().double().numpy()
    axis.plot(path[:, 0], path[:, 2], color="tab:red", label="root path")
    for c, name in enumerate(capture.cameras.names):
        axis.plot(centres[c, 0], centres[c, 2], "ks")
        axis.annotate(name, (centres[c, 0], centres[c, 2]), textcoords="offset points", xytext=(4, 4), fontsize=8)
        axis.arrow(centres[c, 0], centres[c, 2], 0.5 * forward[c, 0], 0.5 * forward[c, 2], head_width=0.08,
                   color="k", length_includes_head=True)
    axis.set_aspect("equal")
    axis.set_xlabel("x (m)")
    axis.set_ylabel("z (m)")
    axis.set_title("top view (y up)")
    axis.legend(fontsize=8)
    figures["cameras"] = _png(figure)
    plt.close(figure)
    return figures


def _step(times: np.ndarray) -> float:
    return float(np.median(np.diff(times))) if len(times) > 1 else 1.0


def _table(rows: list[list[str]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _stills(folder: Path, capture, model, inputs) -> dict[str, str]:
    """One overlay frame (the middle one) per camera, when the footage is found."""
    import tempfile

    import cv2

    from .overlay import _sources, write_overlay_videos

    sources = _sources(capture, inputs)
    names = [name for name in capture.cameras.names if name in sources]
    if not names:
        return {}
    stills = {}
    middle = capture.params.num_frames // 2
    with tempfile.TemporaryDirectory() as scratch:
        paths = write_overlay_videos(folder, scratch, model=model, inputs=[sources[n] for n in names], cameras=names,
                                     max_side=640, frames=middle + 1)
        for name, path in zip(names, paths):
            video = cv2.VideoCapture(str(path))
            count = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
            video.set(cv2.CAP_PROP_POS_FRAMES, max(0, count - 1))
            ok, image = video.read()
            video.release()
            if ok:
                stills[name] = _jpeg(image)
    return stills


def report_html(folder: str | os.PathLike, model=None, inputs: list[Path] | None = None, stills: bool = True) -> str:
    folder = Path(folder)
    capture = load_capture(folder)
    summary = capture.summary
    frames, names = capture.params.num_frames, capture.cameras.names
    errors = capture.reprojection_error_px
    rows = []
    for c, name in enumerate(names):
        seen = np.isfinite(errors[:, c])
        rows.append([name, f"{np.median(errors[seen, c]):.1f}" if seen.any() else "—",
                     f"{np.percentile(errors[seen, c], 90):.1f}" if seen.any() else "—", f"{int(seen.sum())}/{frames}",
                     f"{summary.get('time_offsets_s', {}).get(name, 0.0) or 0.0:+.3f}"])
    unreliable = [int(f) for f in np.flatnonzero(capture.frame_confidence < UNRELIABLE)]
    timings = summary.get("timings_s", {})
    figures = _figures(capture)
    facts = [
        ["frames", f"{frames} ({capture.timestamps[-1] - capture.timestamps[0]:.2f} s)"],
        ["views", ", ".join(names) + (f" (reference {summary['reference_camera']})" if "reference_camera" in summary else "")],
        ["height", f"{summary['height_m']:.2f} m" if "height_m" in summary else "—"],
        ["floor from", str(summary.get("world", {}).get("up_from", "—"))],
        ["mean confidence", f"{float(np.mean(capture.frame_confidence)):.2f}"],
        ["unreliable frames (< 0.5)", f"{len(unreliable)}: {_ranges(unreliable)}" if unreliable else "none"],
    ]
    still_images = _stills(folder, capture, model, inputs) if stills else {}
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>holocap capture report — {html.escape(folder.resolve().name)}</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
        "img{max-width:100%}.stills img{max-height:420px;margin:4px}.warn{color:#a40}</style></head><body>",
        f"<h1>Capture report: {html.escape(folder.resolve().name)}</h1>",
        "<h2>Summary</h2>", _table(facts, ["", ""]),
        "<h2>Reprojection error per view</h2>",
        _table(rows, ["view", "median (px)", "90th pct (px)", "frames seen", "time offset (s)"]),
        f"<h2>Quality over time</h2><img alt='confidence and error' src='data:image/png;base64,{figures['quality']}'>",
        "<p>Confidence: fraction of landmarks seen in the best view × share of seen landmarks fitted within 3σ; "
        "red: unreliable frames.</p>",
        f"<h2>Cameras</h2><img alt='cameras' src='data:image/png;base64,{figures['cameras']}'>",
    ]
    if timings:
        parts += ["<h2>Timings</h2>", _table([[k, f"{v:.1f}"] for k, v in timings.items()], ["stage", "seconds"])]
    if summary.get("warnings"):
        parts += ["<h2>Warnings</h2><ul>"] + [f"<li class='warn'>{html.escape(w)}</li>" for w in summary["warnings"]] + ["</ul>"]
    if still_images:
        parts += [f"<h2>Overlay, frame {frames // 2}</h2><div class='stills'>"]
        parts += [f"<img alt='{html.escape(n)}' title='{html.escape(n)}' src='data:image/jpeg;base64,{d}'>"
                  for n, d in still_images.items()] + ["</div>"]
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _ranges(frames: list[int]) -> str:
    spans, start = [], None
    for i, f in enumerate(frames):
        if start is None:
            start = f
        if i + 1 == len(frames) or frames[i + 1] != f + 1:
            spans.append(f"{start}" if start == f else f"{start}–{f}")
            start = None
    return ", ".join(spans)


def write_report(folder: str | os.PathLike, out: str | os.PathLike, model=None, inputs: list[Path] | None = None,
                 stills: bool = True) -> Path:
    """Write the HTML report of the capture in ``folder`` to ``out``."""
    return write_text_atomic(out, report_html(folder, model=model, inputs=inputs, stills=stills))
