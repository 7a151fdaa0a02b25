"""Export timings on a capture folder: ``python -m holocap.export.benchmark [CAPTURE] [--cameras N]``.

Prints, per format, the seconds to write it (model already built), and the overlay speed at
720p (longer side 1280): drawing alone and end to end (decode + resize + draw + encode).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("capture", nargs="?", default="out/pose2sim")
    parser.add_argument("--cameras", type=int, default=1, help="overlay this many views")
    args = parser.parse_args()
    from holocap.model import HumanModel

    from .api import export_capture
    from .capture_files import load_capture
    from .overlay import OverlayTimings, write_overlay_videos

    start = time.perf_counter()
    model = HumanModel()
    print(f"model build: {time.perf_counter() - start:.1f} s")
    capture = load_capture(args.capture)
    print(f"capture: {capture.params.num_frames} frames, {len(capture.cameras.names)} views")
    with tempfile.TemporaryDirectory() as scratch:
        for file_format in ("glb", "bvh", "npz", "csv"):
            start = time.perf_counter()
            path = export_capture(args.capture, file_format, Path(scratch) / f"capture.{file_format}", model=model)
            print(f"{file_format}: {time.perf_counter() - start:.2f} s, {path.stat().st_size / 1e6:.2f} MB")
        timings = OverlayTimings()
        start = time.perf_counter()
        write_overlay_videos(args.capture, Path(scratch) / "overlay", model=model,
                             cameras=capture.cameras.names[:args.cameras], max_side=1280, timings=timings)
        total = time.perf_counter() - start
        print(f"overlay 720p: {timings.frames} frames; draw {timings.draw_fps:.1f} fps; decode+draw+encode "
              f"{timings.total_fps:.1f} fps; whole call (with posing the mesh) {timings.frames / total:.1f} fps")


if __name__ == "__main__":
    main()
