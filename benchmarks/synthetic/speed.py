"""Seconds per rendered frame: one 512×512 view, 16 samples, OpenImageDenoise (docs/BENCHMARKS.md).

    .venv/bin/python benchmarks/synthetic/speed.py --frames 6 --res 512 --samples 16

Renders ``--frames`` frames of one scene (seed ``--seed``), reporting the Cycles render time per
frame (scene sync + path tracing + denoising + reading the passes) and the whole time per frame
including the model, ground truth and writing the files. The first frame (building Cycles'
kernels and BVH) is reported separately.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--res", type=int, default=512)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-denoise", action="store_true")
    args = parser.parse_args()

    from holocap.model import HumanModel
    from holocap.synth.dataset import SceneRenderer, write_scene_files
    from holocap.synth.regions import mesh_regions
    from holocap.synth.scene import SceneConfig, sample_scene

    model = HumanModel()
    regions = mesh_regions(model)
    config = SceneConfig(num_views=1, num_frames=args.frames, resolution=args.res, samples=args.samples,
                         aspect="square", denoise=not args.no_denoise)
    start = time.perf_counter()
    spec = sample_scene(model, regions, args.seed, config)
    sample_seconds = time.perf_counter() - start
    out = Path(tempfile.mkdtemp(prefix="holocap_synth_speed_"))
    try:
        write_scene_files(out, spec, config, model)
        start = time.perf_counter()
        renderer = SceneRenderer(model, regions, spec, config)
        build_seconds = time.perf_counter() - start
        render, total = [], []
        for frame in range(args.frames):
            start = time.perf_counter()
            render.append(renderer.write_frame(out, frame))
            total.append(time.perf_counter() - start)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    steady = slice(1, None) if args.frames > 1 else slice(0, None)
    print(json.dumps({
        "resolution": f"{args.res}x{args.res}", "samples": args.samples, "denoise": not args.no_denoise,
        "scene_sampling_s": round(sample_seconds, 2), "blender_scene_build_s": round(build_seconds, 2),
        "first_frame_total_s": round(total[0], 2),
        "render_s_per_frame": round(float(np.mean(render[steady])), 3),
        "total_s_per_frame": round(float(np.mean(total[steady])), 3),
        "frames_timed": len(total[steady])}, indent=1))


if __name__ == "__main__":
    main()
