"""The ``holocap`` command line: thin wrappers over the library, clear messages on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="holocap: holistic markerless performance capture.")


@app.callback()
def main() -> None:
    """holocap: holistic markerless performance capture."""


@app.command("model")
def model_meshes(out: Path = typer.Option(Path("out/model"), help="Folder for the results.")) -> None:
    """Build the whole-human model and write its neutral and an expressive posed mesh.

    Exercises the model end to end (shape, expression, gaze, tongue, pose) and writes files
    anyone can open (.ply), with their parameters and a summary.
    """
    import torch
    import trimesh

    from holocap.model import HumanModel
    from holocap.model.body_joints import body_joint_set

    out.mkdir(parents=True, exist_ok=True)
    typer.echo("building the model (the first run builds Anny's cache, about a minute)...")
    model = HumanModel()
    joints = body_joint_set()
    params = model.neutral_params(2)
    # Frame 1: a smile, open jaw, tongue out and up, gaze to the left, a wave of the right arm.
    expression = params.expression.clone()
    for label, value in (("mouthSmileLeft", 0.8), ("mouthSmileRight", 0.8), ("jawOpen", 0.5), ("tongueOut", 0.7)):
        expression[1, model.expression_labels.index(label)] = value
    tongue = params.tongue.clone()
    tongue[1, model.tongue_joint_labels.index("tongue01"), 0] = -0.3
    eye_pose = params.eye_pose.clone()
    eye_pose[1, :, 1] = 0.35
    body_pose = params.body_pose.clone()
    # The right arm hangs along -x; a negative turn about the forward (z) axis raises it.
    body_pose[1, model.body_joint_labels.index("upperarm01.R"), 2] = -1.4
    body_pose[1, model.body_joint_labels.index("lowerarm01.R"), 2] = -0.6
    params = params.replace(expression=expression, tongue=tongue, eye_pose=eye_pose, body_pose=body_pose)
    with torch.no_grad():
        output = model(params, landmark_sets=[joints])
    faces = model.faces.numpy()
    written = []
    for frame, name in enumerate(("neutral", "expressive")):
        path = out / f"{name}.ply"
        trimesh.Trimesh(output.vertices[frame].numpy(), faces, process=False).export(path)
        written.append(path)
    params.save(out / "params.npz", labels=model.param_labels)
    neutral = output.vertices[0]
    summary = {
        "vertices": model.num_vertices,
        "faces": int(faces.shape[0]),
        "bones": len(model.bone_labels),
        "height_m": round(float(neutral[:, 1].max() - neutral[:, 1].min()), 4),
        "parameter_groups": {name: list(shape) for name, shape in model.param_shapes.items()},
        "body_joints_m": {label: [round(float(v), 4) for v in point]
                          for label, point in zip(joints.labels, output.landmarks["body_joints"][0])},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    typer.echo(f"model: {summary['vertices']} vertices, {summary['bones']} bones, "
               f"height {summary['height_m']:.3f} m")
    for name, shape in summary["parameter_groups"].items():
        typer.echo(f"  {name:16s} {tuple(shape)}")
    typer.echo("wrote " + ", ".join(str(p) for p in [*written, out / "params.npz", out / "summary.json"]))


@app.command()
def observe(
    inputs: list[Path] = typer.Argument(..., help="One video, image folder or image per camera."),
    out: Path = typer.Option(..., "-o", "--out", help="Observations file to write (.npz)."),
    start: int = typer.Option(0, min=0, help="First frame."),
    stop: int = typer.Option(None, min=0, help="Stop before this frame (default: the end)."),
    stride: int = typer.Option(1, min=1, help="Take every n-th frame."),
    max_side: int = typer.Option(None, min=64, help="Downscale frames whose long side exceeds this."),
    images: bool = typer.Option(False, "--images", help="Detect every frame independently (no tracking)."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Neither read nor write the detection cache."),
    cache_dir: Path = typer.Option(None, help="Detection cache folder (default: <cache root>/observe)."),
    mirror_average: bool | None = typer.Option(
        None, "--mirror-average/--single-reading",
        help="Also read every frame mirrored and average the two readings; σ grows where they disagree (twice "
             "the detection time, docs/OBSERVE.md). Default: mirror-averaged for one camera, one reading for several "
             "(holocap capture mirror-averages any number)."),
) -> None:
    """Detect body, face and hand landmarks with σ in every frame of every camera (docs/OBSERVE.md).

    Re-runs reuse the cache; an interrupted run resumes where it stopped.
    """
    from holocap.io import InputError
    from holocap.observe import observe as run_observe
    from holocap.observe.mediapipe_holistic import holistic_for

    try:
        detector = holistic_for(len(inputs), mirror_average, max_side=max_side)
        observations, report = run_observe(inputs, detector, start=start, stop=stop, stride=stride, video=not images,
                                           cache=not no_cache, cache_dir=cache_dir, progress=True)
    except InputError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted: the frames detected so far are cached; run the same command again to resume",
                   err=True)
        raise typer.Exit(130)
    for line in report.lines():
        typer.echo(line)
    try:
        observations.save(out)
    except OSError as error:
        typer.echo(f"error: cannot write {out}: {error.strerror or error} (the detections are cached; "
                   "rerun with another -o)", err=True)
        raise typer.Exit(1)
    frames, cameras, landmarks = observations.shape
    rate = report.frames_detected / report.detection_seconds if report.frames_detected else float("nan")
    typer.echo(f"wrote {out}: {frames} frames x {cameras} cameras x {landmarks} landmarks"
               + (f" ({report.frames_detected} frames detected at {rate:.1f} frames/s)" if report.frames_detected else
                  " (all from cache)"))


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="Dataset folder (created; an existing one is resumed)."),
    scenes: int = typer.Option(1, "--scenes", help="Number of scenes (people, motions, rigs)."),
    views: int = typer.Option(4, "--views", help="Cameras per scene, 1-8."),
    frames: int = typer.Option(1, "--frames", help="Contiguous frames per scene."),
    res: int = typer.Option(512, "--res", help="Short image side in pixels (>= 32)."),
    samples: int = typer.Option(16, "--samples", help="Cycles samples per pixel (denoised)."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed; scene i uses a seed derived from it."),
    aspect: str = typer.Option("random", "--aspect", help="random, square, landscape or portrait."),
    motion: list[Path] = typer.Option(None, "--motion", help="BVH file(s) or DeepMimic .txt clip(s) to "
                                      "draw body motion from (default: ../shared/data/cmu_bvh_samples)."),
    jitter: bool = typer.Option(False, "--jitter", help="Hand-held-like camera shake over the frames."),
    closeups: float = typer.Option(0.0, "--closeups", help="Probability that a camera frames the head."),
    ray: str = typer.Option(None, "--ray", help="Ray cluster address ('local' starts one) to spread scenes."),
) -> None:
    """Render synthetic humans with exact ground truth (docs/SYNTH.md); re-runs resume."""
    from holocap.synth import SceneConfig, SynthError, generate

    config = SceneConfig(num_views=views, num_frames=frames, resolution=res, samples=samples, aspect=aspect,
                         motion_files=[str(p) for p in motion] if motion else None, camera_jitter=jitter,
                         closeup_probability=closeups)
    try:
        report = generate(out, scenes, config, seed=seed, ray_address=ray)
    except SynthError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted: finished frames are kept; run the same command again to resume", err=True)
        raise typer.Exit(130)
    per_frame = report.render_seconds / report.rendered_frames if report.rendered_frames else float("nan")
    typer.echo(f"wrote {out}: {report.rendered_frames} frames rendered, {report.skipped_frames} already there"
               + (f" ({per_frame:.2f} s render per frame, all views)" if report.rendered_frames else ""))


@app.command("train-prior")
def train_prior(
    data: Path = typer.Option(..., "--data", help="Folder of CMU BVH files (body poses)."),
    output: Path = typer.Option(..., "-o", "--output", help="Pose prior file to write (.pt)."),
    epochs_body: int = typer.Option(20, help="Training epochs of the body flow."),
    epochs_hand: int = typer.Option(10, help="Training epochs of the hand flow."),
    hand_poses: int = typer.Option(20000, help="Size of the sampled hand-pose library."),
    shape_output: Path = typer.Option(None, help="Also fit the GMM shape prior and write it here."),
    seed: int = typer.Option(0, help="Random seed (split, hand library, initialisation)."),
) -> None:
    """Train the RealNVP body and hand pose priors (and write the joint limits beside them)."""
    import os

    from tqdm import tqdm

    from holocap.model import HumanModel
    from holocap.model.motion import MotionFileError
    from holocap.prior.train import build_data, train_pose_prior, write_prior

    if not data.is_dir():
        raise typer.BadParameter(f"{data} is not a folder", param_hint="--data")
    model = HumanModel()
    try:
        prior_data = build_data(model, data, hand_count=hand_poses, seed=seed)
    except MotionFileError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(1) from None
    bars: dict[str, tqdm] = {}

    def progress(name: str, step: int, total: int, loss: float) -> None:
        if name not in bars:
            bars[name] = tqdm(total=total, desc=f"{name} flow", unit="step")
        bars[name].update(1)
        bars[name].set_postfix(nll=f"{loss:.1f}")

    prior, history = train_pose_prior(model, prior_data, epochs_body=epochs_body, epochs_hand=epochs_hand,
                                      progress=progress, seed=seed)
    for bar in bars.values():
        bar.close()
    limits_path = output.parent / "joint_limits.pt"
    write_prior(prior, output, limits_path)
    for name in ("body", "hand"):
        values = history[name]["val_nll"]
        if values:
            typer.echo(f"{name}: held-out NLL {values[-1]:.1f} nats (train {history[name]['train_nll'][-1]:.1f})")
    typer.echo(f"wrote {output} ({os.path.getsize(output) / 1e6:.2f} MB) and {limits_path}")
    if shape_output is not None:
        from holocap.prior.shape import ShapePrior

        ShapePrior.fit(model, seed=seed).save(shape_output)
        typer.echo(f"wrote {shape_output}")


def embedded_sample_videos() -> list[Path]:
    """The four videos of the embedded Pose2Sim demo (BSD-3-Clause, see its LICENSE)."""
    from importlib import resources

    folder = resources.files("holocap") / "data" / "samples" / "pose2sim_demo" / "videos"
    return sorted(Path(str(path)) for path in folder.iterdir() if path.name.endswith(".mp4"))


def _fields_of_view(text: str | None) -> tuple[float, ...] | None:
    """``--fov``'s comma-separated degrees."""
    if text is None:
        return None
    try:
        return tuple(float(value) for value in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"expected degrees, comma-separated (e.g. 65 or 65,40,40): got '{text}'",
                                 param_hint="--fov") from None


@app.command()
def capture(
    inputs: list[Path] = typer.Argument(None, help="One video, image folder or image per camera "
                                                   "(default: the embedded 4-camera sample)."),
    out: Path = typer.Option(Path("out/capture"), "-o", "--out", help="Folder for the results."),
    height: float = typer.Option(None, min=0.5, max=2.5, help="The subject's height in metres, if known."),
    iterations: int = typer.Option(30, min=1, help="L-BFGS iterations per stage (the body stage gets twice)."),
    window: int = typer.Option(200, min=10, help="Longer videos are fitted in windows of this many frames."),
    overlap: int = typer.Option(20, min=0, help="Frames shared by consecutive windows (cross-faded)."),
    stop: int = typer.Option(None, min=2, help="Use only the first STOP frames of every input."),
    fps: float = typer.Option(None, min=1.0, help="The inputs' frame rate, for image folders (taken as 30 fps "
                                                  "otherwise; videos give their own): time offsets and the "
                                                  "temporal smoothing are set in seconds."),
    calibration: Path = typer.Option(None, help="A known calibration (cameras.json or Qualisys .qca.txt), "
                                                "kept as it is; cameras matched to inputs by name, else in order."),
    same_lens: bool = typer.Option(False, "--same-lens", help="All cameras are one make and model at one zoom: "
                                                              "their common field of view is estimated too."),
    fov: str = typer.Option(None, "--fov", help="The cameras' fields of view across the long image side in "
                                                "degrees, if known (one for all, or comma-separated, one per "
                                                "input): kept instead of the 65° prior."),
    mirror_average: bool = typer.Option(
        True, "--mirror-average/--single-reading",
        help="Also read every frame mirrored and average the two readings; σ grows where they disagree "
             "(docs/OBSERVE.md). On the embedded sample it takes the cameras' focal error from -5.5% to -2%, "
             "at twice the detection time."),
) -> None:
    """Capture the person: observe, initialise, calibrate, fit, and write OUT/ (docs/FORMAT.md).

    No calibration is needed: cameras come from the person (or from --calibration, when known).
    Detections are cached, so a re-run after an interruption resumes.
    """
    from holocap.camera import CameraFileError, load_calibration
    from holocap.export import ExportError, export_capture
    from holocap.fit.capture import CaptureError, CaptureOptions, capture_inputs
    from holocap.io import InputError
    from holocap.model import HumanModel, LandmarkSetError
    from holocap.observe.mediapipe_holistic import MediaPipeHolistic

    inputs = inputs or embedded_sample_videos()
    try:
        cameras = None if calibration is None else load_calibration(calibration)
        model = HumanModel()
        options = CaptureOptions(iterations=iterations, height=height, window=window, overlap=overlap,
                                 cameras=cameras, same_lens=same_lens, fps=fps, fov_deg=_fields_of_view(fov))
        result = capture_inputs(inputs, out, options, model=model, stop=stop,
                                detector=MediaPipeHolistic(mirror_average=mirror_average))
        animation = export_capture(out, "glb", model=model)  # what animators open first
    except (InputError, CaptureError, CameraFileError, LandmarkSetError, ExportError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted: detections so far are cached; run the same command again to resume", err=True)
        raise typer.Exit(130)
    summary = result.summary
    typer.echo(f"captured {summary['frames']} frames from {len(summary['cameras'])} camera(s) "
               f"in {summary['timings_s']['total']:.1f} s; height {summary['height_m']:.2f} m")
    for name, error in summary["reprojection_error_px"].items():
        typer.echo(f"  {name}: median reprojection error {error:.1f} px" if error is not None else f"  {name}: unseen")
    for warning in summary["warnings"]:
        typer.echo(f"warning: {warning}", err=True)
    typer.echo(f"wrote {out / 'capture.npz'}, {out / 'cameras.json'}, {out / 'summary.json'}, {animation}")


@app.command("export")
def export_command(
    capture_folder: Path = typer.Argument(..., metavar="CAPTURE", help="A capture folder (holocap capture -o)."),
    file_format: str = typer.Option("glb", "--format", "-f",
                                    help="glb, bvh, npz, csv, fbx, overlay, report or viewer."),
    out: Path = typer.Option(None, "-o", "--out", help="Output file (default: CAPTURE/export/<name>.<format>)."),
    inputs: list[Path] = typer.Option(None, "--inputs", help="Footage per camera for overlay/report/viewer "
                                                             "(default: the capture's own inputs)."),
) -> None:
    """Export a capture: glTF 2.0 .glb (skinned mesh, expressions), BVH, npz, CSV, FBX, overlay
    videos, an HTML quality report or the browser viewer's folder (docs/EXPORT.md)."""
    import time

    from holocap.export import ExportError, export_capture

    start = time.perf_counter()
    try:
        path = export_capture(capture_folder, file_format.lower(), out, inputs=inputs or None)
    except ExportError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(1)
    size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size
    typer.echo(f"wrote {path} ({size / 1e6:.2f} MB) in {time.perf_counter() - start:.1f} s")


@app.command()
def view(
    capture_folder: Path = typer.Argument(..., metavar="CAPTURE", help="A capture folder (holocap capture -o)."),
    port: int = typer.Option(8765, "--port", min=0, max=65535, help="Port on 127.0.0.1 (0: any free port)."),
    rebuild: bool = typer.Option(False, "--rebuild", help="Rebuild the viewer folder even if it is current."),
    open_browser: bool = typer.Option(False, "--open", help="Also open the page in the default browser."),
) -> None:
    """Play a capture in the browser: builds CAPTURE/export/viewer/ if missing or stale (three.js from
    `npm ci`), then serves it on 127.0.0.1 until Ctrl-C (docs/EXPORT.md, "Browser viewer")."""
    from holocap.export import ExportError
    from holocap.export.web_viewer import prepare_viewer, serve_viewer

    try:
        out, built = prepare_viewer(capture_folder, rebuild=rebuild,
                                    progress=lambda: typer.echo("building the viewer (mesh, animation, videos)..."))
    except ExportError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(1)
    try:
        server = serve_viewer(out, port)
    except OSError as error:
        typer.echo(f"error: cannot listen on 127.0.0.1:{port}: {error.strerror or error} (choose another --port, "
                   "or 0 for any free one)", err=True)
        raise typer.Exit(1)
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    typer.echo(f"{'built' if built else 'serving the current'} {out}")
    typer.echo(f"viewer at {url} (Ctrl-C to stop)")
    if open_browser:
        import webbrowser

        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


if __name__ == "__main__":
    app()
