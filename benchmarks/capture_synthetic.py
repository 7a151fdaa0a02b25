"""Capture on synthetic renders with exact ground truth: body joint errors for 4, 3, 2 and 1 views.

    .venv/bin/holocap synth --out out/synth_capture --scenes 2 --views 4 --frames 12 --res 384 \\
        --samples 4 --seed 20260101
    .venv/bin/python benchmarks/capture_synthetic.py out/synth_capture [--iterations 30] [--ablations] [--json F]
        [--views 4,1] [--variants NAMES] [--temporal W] [--glitches SHARE] [--single-reading]
    .venv/bin/python benchmarks/capture_synthetic.py --summarise F.json [F.json ...]

For every scene of a ``holocap synth`` dataset (the full benchmark set of
``benchmarks/synthetic/make_benchmark_set.py`` works too), MediaPipe Holistic observes each
view's rendered frames, then ``fit_observations`` captures the person from the first 4, 3, 2 and
1 views, without the cameras. Errors on the 22 benchmark body joints against the renders' ground
truth, in mm:

* multi-view: the capture's world is only defined up to a similarity (no calibration), so one
  similarity per sequence — fitted on the estimated camera centres onto the true ones — maps
  it onto the ground truth, and the MPJPE is measured without any per-frame alignment;
* every view count: PA-MPJPE (per-frame Procrustes) and the pelvis-aligned MPJPE, the latter in
  the reference camera's frame, with the acceleration error of those pelvis-aligned joints (the
  mean distance of their second differences from the truth's, mm per frame², a measure of jitter); PA-MPVPE of the whole mesh and of body, hands and face (the head),
  each region aligned on its own;
* with several views, the largest error of the cameras' rotations relative to the reference camera;
  with any, the largest focal-length error (%) and the fitted height's error (%) against the
  rendered person's (the model's height for the true body shape), and the share of the
  detections the consistency check left out (%);
* each variant's PA-MPJPE minus the full method's on the same frames, with a 95% interval from a
  block bootstrap over each sequence's frames (``paired_difference``): "worse" only where the
  whole interval is above zero.

``--ablations`` adds, with all views and with one view, the paper's ablations (no DNN init, no
optimisation, uniform σ, no pose prior, no temporal term), holocap's own (no left/right
relabelling, no self-calibration of the rig, no detector 3D term, no consistency check, and the face
mesh's points counted as independent readings — without the misreading nuisance, and without its
σ factor as well) and two diagnostics: the true
intrinsics (how much the field-of-view prior costs) and, with several views, the true cameras
(the body's own error).

Every view count is fitted on the same detections, mirror-averaged as by ``holocap capture``
unless ``--single-reading``. ``--glitches SHARE`` first corrupts that share of the view-frames with
confident wrong readings (``benchmarks/glitches.py``: legs exchanged, an arm swung, the skeleton
shifted) and adds ``pa_mpjpe_glitched``, the PA-MPJPE of the frames glitched in any fitted view;
the ablation "no consistency check" shows what the capture's temporal consistency check
(``holocap.observe.consistency``) does against them.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import roma
import torch

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO / ".cache"))

from detector_options import add_reading_options  # noqa: E402
from glitches import inject_glitches  # noqa: E402
from holocap.atomic import write_text_atomic  # noqa: E402
from holocap.camera import load_cameras_json, umeyama  # noqa: E402
from holocap.fit.capture import CaptureOptions, body_height, default_priors, fit_observations  # noqa: E402
from holocap.fit.solver import FitWeights  # noqa: E402
from holocap.model import HumanModel, HumanParams  # noqa: E402
from holocap.model.body_joints import body_joint_set  # noqa: E402
from holocap.observe import MediaPipeHolistic, observe  # noqa: E402


def view_folders(scene: Path, cameras: list[str], scratch: Path) -> list[Path]:
    """One folder of frames per camera (links to the renders), as ``holocap.io`` reads them."""
    folders = []
    for index, name in enumerate(cameras):
        folder = scratch / scene.name / name
        folder.mkdir(parents=True, exist_ok=True)
        for image in sorted((scene / "frames").glob(f"*_cam{index}.png")):
            link = folder / image.name
            if not link.exists():
                link.symlink_to(image.resolve())
        folders.append(folder)
    return folders


def in_camera(points: np.ndarray, cameras, name: str) -> np.ndarray:
    """(F, L, 3) world points in the coordinates of camera ``name``."""
    index = cameras.names.index(name)
    R, t = cameras.R[index].double().numpy(), cameras.t[index].double().numpy()
    return points @ R.T + t


def errors(estimate: np.ndarray, truth: np.ndarray, world: tuple | None, estimate_in_camera: np.ndarray,
           truth_in_camera: np.ndarray) -> dict[str, float]:
    """Joint errors (mm) of (F, 22, 3) estimates against the truth.

    The pelvis-aligned error compares both in the reference camera's frame (the only frame the
    two worlds share without calibration)."""
    result = {}
    if world is not None:
        scale, rotation, translation = world
        mapped = scale * estimate @ rotation.T + translation
        result["mpjpe_camera_aligned"] = float(np.linalg.norm(mapped - truth, axis=-1).mean() * 1000)
    per_frame = procrustes_errors(estimate, truth)
    result["pa_mpjpe"] = float(per_frame.mean())
    result["pa_mpjpe_per_frame"] = per_frame.round(2).tolist()
    offset = estimate_in_camera[:, :1] - truth_in_camera[:, :1]
    aligned = estimate_in_camera - offset
    result["pelvis_aligned_mpjpe"] = float(np.linalg.norm(aligned - truth_in_camera, axis=-1).mean() * 1000)
    if len(aligned) >= 3:  # jitter: the joints' second differences against the truth's (mm / frame²)
        result["acceleration_error"] = float(np.linalg.norm(np.diff(aligned, 2, axis=0)
                                                            - np.diff(truth_in_camera, 2, axis=0), axis=-1).mean() * 1000)
    return result


def procrustes_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(F,) mean per-point error (mm) of each frame after its own similarity alignment of (F, N, 3) points."""
    errors = []
    for a, b in zip(estimate, truth):
        s, r, t = umeyama(torch.as_tensor(a), torch.as_tensor(b))
        errors.append(np.linalg.norm((s * torch.as_tensor(a) @ r.T + t).numpy() - b, axis=-1).mean())
    return np.asarray(errors) * 1000


def procrustes_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-point error (mm) after a per-frame similarity alignment of (F, N, 3) points."""
    return float(procrustes_errors(estimate, truth).mean())


def paired_difference(variant: list[np.ndarray], full: list[np.ndarray], block: int = 8, draws: int = 2000,
                      seed: int = 0) -> tuple[float, float, float]:
    """Mean per-frame PA-MPJPE difference (variant − full, mm) over the frames of all sequences, and
    its 95% interval by a circular block bootstrap within each sequence.

    Args:
        variant, full: per sequence, (F_s,) per-frame errors of the same frames.
    Why by hand: scipy.stats.bootstrap resamples independent observations, but a fitted sequence's
    frames are not (the temporal term ties neighbours), so blocks of ``block`` consecutive frames
    (wrapping around, so that the last frames count as often as the others) are resampled instead,
    each sequence on its own (the sequences are the set, not a sample).
    The interval covers the frames' variation only, not that of other sequences.
    """
    generator = np.random.default_rng(seed)
    differences = [np.asarray(v, float) - np.asarray(f, float) for v, f in zip(variant, full)]
    total = sum(len(d) for d in differences)
    sums = np.zeros(draws)
    for difference in differences:
        size = min(block, len(difference))
        starts = generator.integers(0, len(difference), size=(draws, -(-len(difference) // size)))
        picked = difference[((starts[..., None] + np.arange(size)) % len(difference)).reshape(draws, -1)[:, :len(difference)]]
        sums += picked.sum(axis=1)
    low, high = np.percentile(sums / total, [2.5, 97.5])
    return float(np.concatenate(differences).mean()), float(low), float(high)


def vertex_errors(estimate: np.ndarray, truth: np.ndarray, parts: dict[str, list[np.ndarray]]) -> dict[str, float]:
    """PA-MPVPE (mm) of (F, V, 3) vertices: the whole mesh, and each region aligned on its own (hands: each
    hand separately, averaged), as whole-body benchmarks do for hands and face."""
    result = {"pa_mpvpe_full": procrustes_error(estimate, truth)}
    for name, index_sets in parts.items():
        result[f"pa_mpvpe_{name}"] = float(np.mean([procrustes_error(estimate[:, i], truth[:, i]) for i in index_sets]))
    return result


def region_vertices(model) -> dict[str, list[np.ndarray]]:
    """Vertex index sets by holocap.synth's body parts: body (all but head and hands), hands, face (the head)."""
    from holocap.synth.regions import PART_LABELS, mesh_regions

    part = mesh_regions(model).vertex_part
    label = np.asarray(PART_LABELS)[part]
    return {"body": [np.flatnonzero(~np.isin(label, ["head", "left_hand", "right_hand"]))],
            "hands": [np.flatnonzero(label == "left_hand"), np.flatnonzero(label == "right_hand")],
            "face": [np.flatnonzero(label == "head")]}


def rig_rotation_error(estimated, true, reference: str) -> float:
    """The largest error (degrees) of the cameras' rotations relative to the reference camera —
    what an uncalibrated rig can be compared on without any alignment."""
    true = true.select(list(estimated.names))
    r = estimated.names.index(reference)
    found = estimated.R.double() @ estimated.R[r].double().T
    expected = true.R.double() @ true.R[r].double().T
    return float(np.degrees(roma.rotmat_geodesic_distance(found, expected).max()))


def variants(observations, cameras, chosen: list[int], iterations: int, priors: dict, ablations: bool,
             weights: FitWeights, fps: float):
    """(name, observations, options, priors) per run: the full method (with ``weights``, at the
    scene's frame rate ``fps``), and with ``ablations`` the paper's ablations plus the diagnostics."""
    full = CaptureOptions(iterations=iterations, estimate_time_offsets=False, weights=weights, fps=fps)
    yield "full", observations, full, priors
    if not ablations:
        return
    yield "known intrinsics (diagnostic)", observations, replace(full, intrinsics=cameras.K.double().numpy()[chosen]), priors
    if len(chosen) > 1:  # the body's error with the rig's error taken out
        yield "known cameras (diagnostic)", observations, replace(full, cameras=cameras.select(chosen)), priors
    yield "no DNN init", observations, replace(full, initialise_from_detector=False), priors
    yield "no optimisation", observations, replace(full, optimise=False), priors
    yield "no left/right relabelling", observations, replace(full, relabel_swaps=False), priors
    if len(chosen) > 1:  # one view has no rig to calibrate
        yield "no self-calibration", observations, replace(full, self_calibrate=False), priors
    uniform = np.where(observations.visible, np.nanmedian(observations.sigma[observations.visible]), observations.sigma)
    yield "uniform sigma", replace(observations, sigma=uniform.astype(observations.sigma.dtype)), full, priors
    yield "no pose prior", observations, full, {k: v for k, v in priors.items() if k != "pose"}
    yield "no temporal term", observations, replace(full, weights=replace(full.weights, temporal=0.0)), priors
    yield "no consistency check", observations, replace(full, consistency_check=False), priors
    # The face mesh's correlated errors (FitWeights.face_sigma_scale, face_misread_deg): each part, then both.
    yield "no face misreading", observations, replace(full, weights=replace(full.weights, face_misread_deg=None)), priors
    yield "face points independent", observations, replace(full, weights=replace(
        full.weights, face_misread_deg=None, face_sigma_scale=1.0)), priors
    if len(chosen) == 1:  # the term is used with one view only
        without = replace(full, weights=replace(full.weights, detector_pose=0.0))
        yield "no detector 3D term", observations, without, priors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, nargs="?", help="a holocap synth dataset (not needed with --summarise)")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--ablations", action="store_true",
                        help="also run the ablations (with all views and with one view)")
    parser.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    parser.add_argument("--views", type=str, default=None, help="view counts to run, e.g. 4,1 (default: all)")
    parser.add_argument("--variants", type=str, default=None,
                        help="comma-separated variant names to run (default: full, and the ablations with --ablations)")
    parser.add_argument("--temporal", type=float, default=None, help="FitWeights.temporal (default: the shipped one)")
    parser.add_argument("--glitches", type=float, default=0.0,
                        help="share of view-frames to corrupt with confident wrong readings (benchmarks/glitches.py)")
    parser.add_argument("--summarise", type=Path, nargs="+", default=None, metavar="JSON",
                        help="fit nothing: print the tables of earlier runs' --json files (e.g. one set's scenes run in parts)")
    add_reading_options(parser)
    arguments = parser.parse_args()
    if arguments.summarise is not None:
        table = {}
        for path in arguments.summarise:
            for row in json.loads(path.read_text()):
                table.setdefault((row["views"], row["variant"]), []).append(row)
        print_table(table)
        print_paired_differences(table)
        return
    if arguments.dataset is None:
        parser.error("a dataset is needed unless --summarise is given")
    detector = MediaPipeHolistic(mirror_average=arguments.mirror_average)
    model = HumanModel()
    joints = body_joint_set()
    parts = region_vertices(model)
    priors = default_priors()
    table: dict[tuple[int, str], list[dict]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        for scene in sorted(arguments.dataset.glob("scene_*")):
            info = json.loads((scene / "scene.json").read_text())
            cameras = load_cameras_json(scene / "cameras.json")
            names = list(info["camera_names"])
            frames = sorted((scene / "frames").glob("[0-9][0-9][0-9][0-9][0-9][0-9].npz"))
            if len(frames) < info["num_frames"]:
                print(f"{scene.name}: {len(frames)} of {info['num_frames']} frames rendered, skipped")
                continue
            truth = np.stack([np.load(frame)["body_joints"] for frame in frames]).astype(np.float64)
            true_vertices = np.stack([np.load(frame)["vertices"] for frame in frames]).astype(np.float64)
            true_height = body_height(model, HumanParams.load(scene / "params.npz").body_shape)
            observations, _ = observe(view_folders(scene, names, Path(scratch)), detector, progress=False)
            glitched = np.zeros(observations.visible.shape[:2], dtype=bool)
            if arguments.glitches > 0:
                observations, glitched = inject_glitches(observations, arguments.glitches, seed=int(scene.name[-5:]))
            counts = range(len(names), 0, -1) if arguments.views is None else map(int, arguments.views.split(","))
            for count in counts:
                chosen = list(range(count))
                subset = observations.select_cameras(chosen)
                sizes = cameras.image_size.numpy()[chosen]
                for name, observed, options, used_priors in variants(
                        subset, cameras, chosen, arguments.iterations, priors,
                        (arguments.ablations and count in (len(names), 1)) or arguments.variants is not None,
                        FitWeights() if arguments.temporal is None else FitWeights(temporal=arguments.temporal),
                        float(info["fps"])):
                    if arguments.variants is not None and name not in arguments.variants.split(","):
                        continue
                    try:
                        capture = fit_observations(model, observed, sizes, priors=used_priors, options=options)
                    except Exception as error:  # a failed capture is a result, not a crash of the benchmark
                        print(f"{scene.name}, {count} views, {name}: capture failed: {error}")
                        continue
                    with torch.no_grad():
                        output = model(capture.params, landmark_sets=[joints])
                    estimate = output.landmarks["body_joints"].double().numpy()
                    world = None
                    if len(capture.cameras) >= 3:
                        true_centres = cameras.select(list(capture.cameras.names)).centers.double()
                        world = tuple(x.numpy() for x in umeyama(capture.cameras.centers.double(), true_centres))
                    reference = capture.summary["reference_camera"]
                    n = len(estimate)
                    result = errors(estimate, truth[:n], world, in_camera(estimate, capture.cameras, reference),
                                    in_camera(truth[:n], cameras, reference))
                    result.update(vertex_errors(output.vertices.double().numpy(), true_vertices[:n], parts))
                    frames_glitched = glitched[:n, chosen].any(axis=1)
                    if frames_glitched.any():
                        result["pa_mpjpe_glitched"] = procrustes_error(estimate[frames_glitched],
                                                                       truth[:n][frames_glitched])
                    if len(capture.cameras) >= 2:
                        result["rig_rotation_max_deg"] = rig_rotation_error(capture.cameras, cameras, reference)
                    result["height_error_percent"] = (capture.summary["height_m"] / true_height - 1) * 100
                    if capture.summary["outlier_detections"] is not None:  # readings the consistency check left out
                        result["outliers_left_out_percent"] = (100.0 * sum(capture.summary["outlier_detections"].values())
                                                               / max(int(observed.visible.sum()), 1))
                    true_focal = cameras.select(list(capture.cameras.names)).focal.double()
                    result["focal_error_max_percent"] = float(
                        (capture.cameras.focal.double() / true_focal - 1).abs().max() * 100)
                    result.update(scene=scene.name, views=count, variant=name)
                    table.setdefault((count, name), []).append(result)
                    print(f"{scene.name}, {count} views, {name}: "
                          + ", ".join(f"{k} {v:.1f}" for k, v in result.items() if isinstance(v, float)), flush=True)
                    if arguments.json is not None:  # after every run, so that a stopped benchmark keeps its figures
                        write_text_atomic(arguments.json, json.dumps([row for rows in table.values() for row in rows],
                                                                     indent=1))
    print_table(table)
    print_paired_differences(table)


def print_table(table: dict[tuple[int, str], list[dict]]) -> None:
    """Each view count's and variant's figures, averaged over its sequences."""
    keys = ["mpjpe_camera_aligned", "pa_mpjpe", "pa_mpjpe_glitched", "pelvis_aligned_mpjpe", "acceleration_error", "pa_mpvpe_full", "pa_mpvpe_body",
            "pa_mpvpe_hands", "pa_mpvpe_face", "rig_rotation_max_deg", "focal_error_max_percent", "height_error_percent", "outliers_left_out_percent"]
    print("| views | variant | " + " | ".join(keys) + " | sequences |")
    print("|---:|---|" + "---:|" * (len(keys) + 1))
    for (count, name), rows in sorted(table.items(), key=lambda item: (-item[0][0], item[0][1] != "full")):

        def mean(key):
            values = [row[key] for row in rows if key in row]
            return f"{np.mean(values):.1f}" if values else "—"

        print(f"| {count} | {name} | " + " | ".join(mean(k) for k in keys) + f" | {len(rows)} |")


def print_paired_differences(table: dict[tuple[int, str], list[dict]]) -> None:
    """Each variant's PA-MPJPE against the full method's on the same sequences and frames."""
    rows = []
    for (count, name), results in sorted(table.items(), key=lambda item: (-item[0][0], item[0][1])):
        full = {row["scene"]: row for row in table.get((count, "full"), []) if "pa_mpjpe_per_frame" in row}
        shared = [row for row in results if row["scene"] in full and "pa_mpjpe_per_frame" in row]
        if name == "full" or not shared:
            continue
        mean, low, high = paired_difference([row["pa_mpjpe_per_frame"] for row in shared],
                                            [full[row["scene"]]["pa_mpjpe_per_frame"] for row in shared])
        verdict = "worse" if low > 0 else "better" if high < 0 else "not separated"
        rows.append(f"| {count} | {name} | {mean:+.1f} | [{low:+.1f}, {high:+.1f}] | {verdict} | {len(shared)} |")
    if rows:
        print("\nPA-MPJPE minus the full method's, per frame (mm; 95% block-bootstrap interval over frames)")
        print("| views | variant | difference | interval | | sequences |")
        print("|---:|---|---:|---|---|---:|")
        print("\n".join(rows))


if __name__ == "__main__":
    main()
