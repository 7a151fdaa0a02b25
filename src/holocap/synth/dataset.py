"""Synthetic datasets on disk: scenes rendered frame by frame, resumable, optionally over Ray.

Layout and file formats: docs/FORMAT.md (``holocap.synth_dataset`` and friends) and docs/SYNTH.md.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from holocap.atomic import write_atomic, write_text_atomic
from holocap.synth import groundtruth
from holocap.synth.regions import PART_LABELS, REGION_LABELS, MeshRegions, mesh_regions
from holocap.synth.scene import SceneConfig, SceneSpec, SynthError, appearance_arrays, sample_scene

DATASET_FORMAT, SCENE_FORMAT, FRAME_FORMAT, VIEW_FORMAT = (
    "holocap.synth_dataset", "holocap.synth_scene", "holocap.synth_frame", "holocap.synth_view")
VERSION = 1


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset made with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def scene_name(index: int) -> str:
    return f"scene_{index:05d}"


def camera_names(num_views: int) -> list[str]:
    return [f"cam{c}" for c in range(num_views)]


def write_json(path: Path, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=1))


def write_npz_compressed(path: Path, arrays: dict[str, np.ndarray]) -> None:
    def write(tmp):
        with open(tmp, "wb") as stream:
            np.savez_compressed(stream, **arrays)
    write_atomic(path, write, ".npz")


def write_png(path: Path, rgb: np.ndarray) -> None:
    def write(tmp):
        if not cv2.imwrite(tmp, np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 3]):
            raise OSError(f"could not write {path}")
    write_atomic(path, write, ".png")


def frame_done_path(scene_dir: Path, frame: int) -> Path:
    return scene_dir / "frames" / f"{frame:06d}.done"


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


class SceneRenderer:
    """Renders the frames of one scene spec to ``scene_dir`` (one process, one bpy scene)."""

    def __init__(self, model, regions: MeshRegions, spec: SceneSpec, config: SceneConfig, threads: int = 0):
        from holocap.model.body_joints import body_joint_set
        from holocap.synth.blender import BlenderScene

        self.model, self.regions, self.spec, self.config = model, regions, spec, config
        self.joint_set = body_joint_set()
        distractor = None
        if spec.distractor_appearance is not None:
            distractor = appearance_arrays(regions, spec.distractor_appearance)
        self.scene = BlenderScene(regions.faces, model.num_vertices, appearance_arrays(regions, spec.appearance),
                                  spec.environment, samples=config.samples, denoise=config.denoise, threads=threads,
                                  distractor_appearance=distractor)

    def frame_geometry(self, frame: int):
        with torch.no_grad():
            output = self.model(self.spec.params.frames([frame]), landmark_sets=[self.joint_set])
            distractor = None
            if self.spec.distractor_params is not None:
                distractor = self.model(self.spec.distractor_params.frames([frame])).vertices[0].double().numpy()
        return output, distractor

    def render_frame(self, frame: int) -> list[dict]:
        """Render every view of ``frame``; returns per view the image and its labels."""
        output, distractor = self.frame_geometry(frame)
        vertices = output.vertices[0].double().numpy()
        self.scene.set_vertices(vertices, distractor)
        views = []
        for c in range(len(self.spec.K)):
            width, height = (int(x) for x in self.spec.image_size[c])
            K, R, t = self.spec.K[c], self.spec.R[frame, c], self.spec.t[frame, c]
            start = time.perf_counter()
            rendered = self.scene.render_view(K, R, t, width, height)
            seconds = time.perf_counter() - start
            pixels, depth = groundtruth.project(vertices, K, R, t)
            views.append({
                "rgb": rendered.rgb, "seconds": seconds, "rendered": rendered,
                "vertices_2d": pixels.astype(np.float32), "vertex_depth": depth.astype(np.float32),
                "visible": groundtruth.visibility(pixels, depth, rendered.depth),
                "segmentation": groundtruth.segmentation(rendered.part_scores),
                "alpha": np.clip(rendered.person_alpha * 255 + 0.5, 0, 255).astype(np.uint8),
                "depth": rendered.depth.astype(np.float32)})
        return views, output

    def write_frame(self, scene_dir: Path, frame: int) -> float:
        views, output = self.render_frame(frame)
        frames_dir = scene_dir / "frames"
        C = len(views)
        write_npz_compressed(frames_dir / f"{frame:06d}.npz", {
            "format": np.array(FRAME_FORMAT), "version": np.array(VERSION), "frame": np.array(frame),
            "vertices": output.vertices[0].numpy().astype(np.float32),
            "joints": output.joints[0].numpy().astype(np.float32),
            "body_joints": output.landmarks["body_joints"][0].numpy().astype(np.float32),
            "camera_names": np.array(camera_names(C)), "K": self.spec.K.astype(np.float64),
            "R": self.spec.R[frame].astype(np.float64), "t": self.spec.t[frame].astype(np.float64),
            "image_size": self.spec.image_size.astype(np.int64)})
        for c, view in enumerate(views):
            stem = f"{frame:06d}_cam{c}"
            write_png(frames_dir / f"{stem}.png", view["rgb"])
            write_npz_compressed(frames_dir / f"{stem}.npz", {
                "format": np.array(VIEW_FORMAT), "version": np.array(VERSION),
                **{key: view[key] for key in ("vertices_2d", "vertex_depth", "visible", "segmentation", "alpha",
                                              "depth")}})
        seconds = float(sum(v["seconds"] for v in views))
        write_json(frame_done_path(scene_dir, frame), {"frame": frame, "render_seconds": round(seconds, 3),
                                                       "views": C})
        return seconds


def write_scene_files(scene_dir: Path, spec: SceneSpec, config: SceneConfig, model) -> None:
    from holocap.camera import Cameras, save_cameras_json

    scene_dir.mkdir(parents=True, exist_ok=True)
    C = len(spec.K)
    cameras = Cameras(names=camera_names(C), K=torch.as_tensor(spec.K), dist=torch.zeros(C, 4, dtype=torch.float64),
                      R=torch.as_tensor(spec.R[0]), t=torch.as_tensor(spec.t[0]),
                      image_size=torch.as_tensor(spec.image_size), time_offset=torch.zeros(C, dtype=torch.float64))
    save_cameras_json(cameras, scene_dir / "cameras.json")
    spec.params.save(scene_dir / "params.npz", labels=model.param_labels)
    if spec.distractor_params is not None:
        spec.distractor_params.save(scene_dir / "distractor_params.npz", labels=model.param_labels)
    write_json(scene_dir / "scene.json", _jsonable({
        "format": SCENE_FORMAT, "version": VERSION, "seed": spec.seed, "fps": spec.fps,
        "num_frames": config.num_frames, "camera_names": camera_names(C),
        "image_size": spec.image_size, "camera_jitter": config.camera_jitter, "info": spec.info,
        "appearance": spec.appearance, "environment": spec.environment, "part_labels": PART_LABELS,
        "region_labels": REGION_LABELS}))


@dataclass
class GenerationReport:
    rendered_frames: int
    skipped_frames: int
    render_seconds: float  # Cycles time, summed over views
    wall_seconds: float


def _check_manifest(out: Path, manifest: dict) -> None:
    path = out / "manifest.json"
    if not path.exists():
        return
    try:
        existing = json.loads(path.read_text())
    except ValueError as exc:
        raise SynthError(f"{path}: not a readable manifest ({exc})") from exc
    if existing.get("format") != DATASET_FORMAT:
        raise SynthError(f"{path}: not a holocap synthetic dataset (format {existing.get('format')!r})")
    if existing.get("seed") != manifest["seed"]:
        raise SynthError(f"{out} holds a dataset made with seed {existing.get('seed')}, not {manifest['seed']}: "
                         "choose another --out or the same settings to resume")
    old, new = existing.get("config") or {}, manifest["config"]
    changed = [f"{key} {old.get(key)!r} -> {new[key]!r}" for key in new if old.get(key) != new[key]]
    if changed:
        raise SynthError(f"{out} holds a dataset made with other settings ({', '.join(changed)}): "
                         "choose another --out or the same settings to resume")
    if existing.get("num_scenes", 0) > manifest["num_scenes"]:  # a shorter rerun keeps the longer listing
        manifest["num_scenes"] = int(existing["num_scenes"])
        manifest["scenes"] = [scene_name(i) for i in range(manifest["num_scenes"])]


def scene_is_done(scene_dir: Path, num_frames: int) -> bool:
    return all(frame_done_path(scene_dir, f).exists() for f in range(num_frames))


def render_scene(model, regions: MeshRegions, out: Path, index: int, seed: int, config: SceneConfig,
                 on_frame: Callable[[float], None] | None = None, threads: int = 0) -> tuple[int, int, float]:
    """Render scene ``index`` (skipping finished frames); returns (rendered, skipped, render seconds)."""
    scene_dir = out / scene_name(index)
    todo = [f for f in range(config.num_frames) if not frame_done_path(scene_dir, f).exists()]
    skipped = config.num_frames - len(todo)
    if not todo:
        return 0, skipped, 0.0
    spec = sample_scene(model, regions, scene_seed(seed, index), config)
    if not (scene_dir / "scene.json").exists():
        write_scene_files(scene_dir, spec, config, model)
    renderer = SceneRenderer(model, regions, spec, config, threads=threads)
    total = 0.0
    for frame in todo:
        seconds = renderer.write_frame(scene_dir, frame)
        total += seconds
        if on_frame is not None:
            on_frame(seconds)
    return len(todo), skipped, total


def generate(out: Path, num_scenes: int, config: SceneConfig, seed: int = 0, ray_address: str | None = None,
             progress: bool = True, model=None) -> GenerationReport:
    """Render ``num_scenes`` scenes to ``out``; finished frames are kept, so a rerun resumes."""
    if num_scenes < 1:
        raise SynthError(f"--scenes must be at least 1 (got {num_scenes})")
    config.validate()
    out = Path(out)
    manifest = {"format": DATASET_FORMAT, "version": VERSION, "seed": int(seed), "num_scenes": int(num_scenes),
                "config": config.to_json(), "part_labels": PART_LABELS,
                "scenes": [scene_name(i) for i in range(num_scenes)],
                "layout": "scene_NNNNN/{scene.json,cameras.json,params.npz,frames/FFFFFF{.npz,.done,_camC.png,_camC.npz}}"}
    if ray_address is not None:
        try:
            import ray  # noqa: F401
        except ImportError as exc:
            raise SynthError("--ray needs Ray, which is not installed: pip install 'ray==2.60.0' (or pip install -e '.[ray]')") from exc
    _check_manifest(out, manifest)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "manifest.json", manifest)
    start = time.perf_counter()
    if ray_address is not None:
        return _generate_ray(out, num_scenes, config, seed, ray_address, start)
    if model is None:
        from holocap.model import HumanModel

        model = HumanModel()
    regions = mesh_regions(model)
    done_before = sum(frame_done_path(out / scene_name(i), f).exists()
                      for i in range(num_scenes) for f in range(config.num_frames))
    from tqdm import tqdm

    bar = tqdm(total=num_scenes * config.num_frames, initial=done_before, unit="frame", disable=not progress,
               desc="synth", dynamic_ncols=True)
    rendered = skipped = 0
    render_seconds = 0.0
    try:
        for index in range(num_scenes):
            r, s, seconds = render_scene(model, regions, out, index, seed, config, on_frame=lambda _s: bar.update(1))
            rendered, skipped, render_seconds = rendered + r, skipped + s, render_seconds + seconds
    finally:
        bar.close()
    return GenerationReport(rendered, skipped, render_seconds, time.perf_counter() - start)


def _generate_ray(out: Path, num_scenes: int, config: SceneConfig, seed: int, address: str, start: float
                  ) -> GenerationReport:
    try:
        import ray
    except ImportError as exc:
        raise SynthError("--ray needs Ray, which is not installed: pip install 'ray==2.60.0' (or pip install -e '.[ray]')") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(address=None if address in ("local", "") else address)
    try:
        return _render_on_ray(ray, out, num_scenes, config, seed, start)
    finally:
        if started:
            ray.shutdown()  # a local instance's worker processes end with the job


def _render_on_ray(ray, out: Path, num_scenes: int, config: SceneConfig, seed: int, start: float) -> GenerationReport:
    """One Ray task per scene; each worker builds its own model."""

    @ray.remote(num_cpus=1)
    def work(index: int):
        from holocap.model import HumanModel

        model = HumanModel()
        return render_scene(model, mesh_regions(model), out, index, seed, config)

    from tqdm import tqdm

    pending = [work.remote(i) for i in range(num_scenes)]
    rendered = skipped = 0
    seconds = 0.0
    with tqdm(total=num_scenes, unit="scene", desc="synth (ray)") as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            r, s, t = ray.get(ready[0])
            rendered, skipped, seconds = rendered + r, skipped + s, seconds + t
            bar.update(1)
    return GenerationReport(rendered, skipped, seconds, time.perf_counter() - start)
