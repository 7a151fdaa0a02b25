"""The fixed-seed synthetic benchmark set used by the capture benchmarks (generated, not committed).

    .venv/bin/python benchmarks/synthetic/make_benchmark_set.py --out out/synth_benchmark

Default: 8 sequences x 4 views x 60 frames at 540p (short side 540: 960x540 landscape or 540x960
portrait views), 16 samples with denoising, seed 20260101 — varied people (Anny's population
distribution), CMU motions (mirrored copies too), rigs, lighting and occluders; hand-held camera
shake off so that cameras are static per sequence, as calibrated capture rigs are. It is exactly
``holocap synth --out OUT --scenes 8 --views 4 --frames 60 --res 540 --samples 16 --seed 20260101``:
rerunning resumes, so it can be built over several sessions (or spread with ``--ray``).
About 8 * 60 * 4 views * ~6-10 s on a 2-core machine: build it on a bigger one or with Ray.
``--small`` is the subset a 2-core machine renders in well under an hour (4 sequences x 4 views x
20 frames, 8 samples, same seed and resolution; a dataset of its own, not a prefix of the full set).

``--motion-set`` animates the people with pybullet_data's DeepMimic clips instead of the CMU
samples (whose 5-frame windows, slowed down to fill a sequence, are nearly still): continuous
walks, runs, jumps, kicks, punches, dances and spins at their own 24-60 fps, so that the capture's
temporal term, consistency check and self-calibration meet motion as videos have it:

    .venv/bin/python benchmarks/synthetic/make_benchmark_set.py --motion-set --out out/synth_motion

(4 sequences x 4 views x 40 frames at 540p, 8 samples, same seed: 4701 s on the shared 2-core VM
beside other jobs, 2026-12-14; the seed drew a run, a spin, a run again and a walk.) ``--scenes 8``
extends it with a spin, a run, a kick and a run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

BENCHMARK = {"scenes": 8, "views": 4, "frames": 60, "res": 540, "samples": 16, "seed": 20260101}
SMALL = {"scenes": 4, "frames": 20, "samples": 8}
MOTION_SET = {"scenes": 4, "frames": 40, "samples": 8}
# The upright clips: the capture's detector and initialisation expect a person on their feet, so
# the floor-bound and inverted ones (crawl, roll, get-ups, cartwheel, backflip) are left out.
UPRIGHT_CLIPS = ("walk", "run", "jump", "kick", "punch", "dance_a", "dance_b", "spin", "spinkick")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/synth_benchmark"))  # out/ is git-ignored
    parser.add_argument("--ray", default=None, help="Ray address ('local' starts one)")
    parser.add_argument("--quick", action="store_true", help="a 2 x 2 x 4 frames, 128 px preview with the same seed")
    parser.add_argument("--small", action="store_true", help="4 x 4 views x 20 frames at 540p, 8 samples")
    parser.add_argument("--motion-set", action="store_true",
                        help="DeepMimic clips, 4 x 4 views x 40 frames at 540p, 8 samples (with --quick: its preview)")
    parser.add_argument("--scenes", type=int, default=None,
                        help="this many sequences instead of the set's own count; each scene's seed depends only on "
                             "its index, so a rerun with more extends a set without changing its first scenes")
    args = parser.parse_args()

    from holocap.model.motion import deepmimic_motion_dir
    from holocap.synth import SceneConfig, generate

    spec = dict(BENCHMARK)
    if args.motion_set:
        spec.update(MOTION_SET)
    if args.quick:
        spec.update(scenes=2, views=2, frames=4, res=128, samples=4)
    elif args.small:
        spec.update(SMALL)
    if args.scenes is not None:
        spec.update(scenes=args.scenes)
    motion_files = ([str(deepmimic_motion_dir() / f"humanoid3d_{clip}.txt") for clip in UPRIGHT_CLIPS]
                    if args.motion_set else None)
    config = SceneConfig(num_views=spec["views"], num_frames=spec["frames"], resolution=spec["res"],
                         samples=spec["samples"], motion_files=motion_files)
    report = generate(args.out, spec["scenes"], config, seed=spec["seed"], ray_address=args.ray)
    print(f"{args.out}: {report.rendered_frames} frames rendered, {report.skipped_frames} already there, "
          f"{report.wall_seconds:.0f} s")


if __name__ == "__main__":
    main()
