"""``export_capture``: one call from a capture folder to a file (what ``holocap export`` runs)."""

from __future__ import annotations

import os
from pathlib import Path

from .capture_files import ExportError, load_capture

FORMATS = ("glb", "bvh", "npz", "csv", "fbx", "overlay", "report", "viewer")
PROTECTED = ("capture.npz", "cameras.json", "summary.json", "observations.npz")


def default_output(folder: Path, file_format: str) -> Path:
    """``CAPTURE/export/<capture name>.<ext>`` (overlay, viewer: the folders ``CAPTURE/export/overlay``,
    ``CAPTURE/export/viewer``)."""
    folder = Path(folder)
    if file_format in ("overlay", "viewer"):
        return folder / "export" / file_format
    extension = "html" if file_format == "report" else file_format
    return folder / "export" / f"{folder.resolve().name or 'capture'}.{extension}"


def export_capture(folder: str | os.PathLike, file_format: str, out: str | os.PathLike | None = None,
                   model=None, inputs: list[Path] | None = None) -> Path:
    """Export the capture in ``folder`` as ``file_format`` to ``out``; returns what was written.

    Formats: glb, bvh, npz, csv, fbx (a file each; fbx through Blender); overlay (a folder of ``<camera>.mp4``); report
    (an HTML file); viewer (a folder the browser viewer plays, needs three.js from ``npm ci``). inputs: the footage
    for overlay/report/viewer (default: summary.json's inputs).

    Raises ExportError for an unknown format, an unreadable capture folder (naming the file), or
    an output that would overwrite one of the capture's own files.
    """
    if file_format not in FORMATS:
        raise ExportError(f"unknown export format {file_format!r}: choose one of {', '.join(FORMATS)}")
    folder = Path(folder)
    out = Path(out) if out is not None else default_output(folder, file_format)
    if out.resolve().parent == folder.resolve() and out.name in PROTECTED:
        raise ExportError(f"{out}: is one of the capture's own files; choose another output with -o")
    if file_format == "viewer":
        from .web_viewer import write_viewer

        return write_viewer(folder, out, model=model, inputs=inputs)
    capture = load_capture(folder)
    if model is None:
        from holocap.model import HumanModel

        model = HumanModel()
    if file_format == "overlay":
        from .overlay import write_overlay_videos

        write_overlay_videos(folder, out, model=model, inputs=inputs)
        return out
    if file_format == "report":
        from .report import write_report

        return write_report(folder, out, model=model, inputs=inputs)
    if file_format in ("glb", "bvh", "fbx"):
        from .animation import skinned_animation

        animation = skinned_animation(model, capture.params, capture.timestamps)
        if file_format == "fbx":
            from .fbx import write_fbx

            return write_fbx(animation, out)
        if file_format == "glb":
            from .gltf import write_glb

            return write_glb(animation, out)
        from .bvh import write_bvh

        return write_bvh(animation, out)
    from .tables import write_csv, write_npz

    return write_npz(model, capture, out) if file_format == "npz" else write_csv(model, capture, out)
