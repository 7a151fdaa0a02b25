"""The scene sampler: one seed → identity, motion, appearance, environment and camera rig.

All randomness of a scene comes from ``numpy.random.SeedSequence(seed)``, split into
independent streams for identity, body motion, hands, face, appearance, environment and
cameras (the paper's splice of body, hands and face from independent sources), so changing
one part of the sampler leaves the others' draws alone.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from holocap.model import HumanModel, HumanParams
from holocap.synth.regions import PART_LABELS, MeshRegions

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_MOTION_DIR = REPO_ROOT.parent / "shared" / "data" / "cmu_bvh_samples"

#: Monk Skin Tone scale (sRGB hex), light to dark: the full range of human skin tones.
MONK_SKIN_TONES = ["f6ede4", "f3e7db", "f7ead0", "eadaba", "d7bd96", "a07e56", "825c43", "604134", "3a312a", "292420"]
IRIS_COLOURS = [(0.08, 0.04, 0.02), (0.2, 0.1, 0.04), (0.12, 0.2, 0.35), (0.15, 0.22, 0.1), (0.25, 0.18, 0.08)]
HAIR_COLOURS = [(0.01, 0.008, 0.006), (0.05, 0.03, 0.015), (0.15, 0.08, 0.03), (0.5, 0.35, 0.15), (0.3, 0.08, 0.02),
                (0.4, 0.4, 0.4)]
PATTERNS = ["plain", "noise", "checker", "wave", "brick"]
ASPECTS = {"square": (1.0,), "landscape": (4 / 3, 16 / 9), "portrait": (3 / 4, 9 / 16)}
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

#: Hand gestures: curl of (thumb, index, middle, ring, pinky) in [0, 1].
GESTURES = {
    "open": (0.0, 0.0, 0.0, 0.0, 0.0), "fist": (0.7, 1.0, 1.0, 1.0, 1.0), "point": (0.7, 0.0, 1.0, 1.0, 1.0),
    "peace": (0.7, 0.0, 0.0, 1.0, 1.0), "thumbs_up": (0.0, 1.0, 1.0, 1.0, 1.0), "ok": (0.6, 0.6, 0.0, 0.0, 0.0),
    "grip": (0.4, 0.6, 0.6, 0.6, 0.6), "rock": (0.6, 0.0, 1.0, 1.0, 0.0), "relaxed": (0.2, 0.25, 0.3, 0.35, 0.4),
}


class SynthError(ValueError):
    """An impossible synthesis request (the message says what to change)."""


@dataclass
class SceneConfig:
    """What to render; every scene of a dataset shares it."""

    num_views: int = 4
    num_frames: int = 1
    resolution: int = 512  # the short image side, pixels
    samples: int = 16
    aspect: str = "random"  # random | square | landscape | portrait
    denoise: bool = True
    motion_files: list[str] | None = None  # BVH files or DeepMimic clips; None: every .bvh of DEFAULT_MOTION_DIR
    max_occluders: int = 3
    distractor_probability: float = 0.3
    camera_jitter: bool = False
    fill: tuple[float, float] = (0.55, 0.9)  # fraction of the frame the subject's box fills
    closeup_probability: float = 0.0  # chance that a camera frames the head and shoulders instead of the body

    def validate(self) -> None:
        if self.num_views < 1 or self.num_views > 8:
            raise SynthError(f"--views must be between 1 and 8 (got {self.num_views})")
        if self.num_frames < 1:
            raise SynthError(f"--frames must be at least 1 (got {self.num_frames})")
        if self.resolution < 32 or self.resolution > 4096:
            raise SynthError(f"--res must be between 32 and 4096 pixels (got {self.resolution})")
        if self.samples < 1:
            raise SynthError(f"--samples must be at least 1 (got {self.samples})")
        if self.aspect not in ("random", *ASPECTS):
            raise SynthError(f"--aspect must be random, square, landscape or portrait (got {self.aspect!r})")
        for path in self.resolved_motion_files():
            if not Path(path).is_file():
                raise SynthError(f"motion file {path} does not exist")
            if Path(path).suffix.lower() not in (".bvh", ".txt"):
                raise SynthError(f"motion file {path} is neither a .bvh file nor a DeepMimic .txt clip")

    def resolved_motion_files(self) -> list[str]:
        if self.motion_files is not None:
            if not self.motion_files:
                raise SynthError("no motion files given")
            return [str(p) for p in self.motion_files]
        files = sorted(str(p) for p in DEFAULT_MOTION_DIR.glob("*.bvh"))
        if not files:
            raise SynthError(f"no .bvh motion files in {DEFAULT_MOTION_DIR}; pass motion files explicitly")
        return files

    def to_json(self) -> dict:
        return {"num_views": self.num_views, "num_frames": self.num_frames, "resolution": self.resolution,
                "samples": self.samples, "aspect": self.aspect, "denoise": self.denoise,
                "motion_files": None if self.motion_files is None else [str(p) for p in self.motion_files],
                "max_occluders": self.max_occluders, "distractor_probability": self.distractor_probability,
                "camera_jitter": self.camera_jitter, "fill": list(self.fill),
                "closeup_probability": self.closeup_probability}


@dataclass
class SceneSpec:
    """Everything needed to render a scene and to label it."""

    seed: int
    params: HumanParams  # the subject over F frames
    K: np.ndarray  # (C, 3, 3)
    R: np.ndarray  # (F, C, 3, 3) world → camera
    t: np.ndarray  # (F, C, 3)
    image_size: np.ndarray  # (C, 2) width, height
    appearance: dict
    environment: dict
    fps: float
    info: dict = field(default_factory=dict)
    distractor_params: HumanParams | None = None
    distractor_appearance: dict | None = None


# --------------------------------------------------------------------------- identity
@lru_cache(maxsize=2)
def _shape_distribution(model: HumanModel):
    from anny.shape_distribution import SimpleShapeDistribution

    return SimpleShapeDistribution(model.anny)


def sample_identity(model: HumanModel, rng: np.random.Generator) -> tuple[HumanParams, dict]:
    """Body, face and hand shape: Anny's age-conditioned phenotype distribution (WHO-calibrated
    height for age, both sexes, ages 2–90 years) plus small Gaussian local changes."""
    distribution = _shape_distribution(model)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(rng.integers(2**31)))
        age_years = torch.tensor([float(rng.uniform(2.0, 90.0))], dtype=torch.float64)
        distribution.morphological_age_distribution = torch.distributions.Uniform(age_years, age_years + 1e-6)
        morphological_age, phenotype = distribution.sample(1)
    params = model.neutral_params(1)
    body_shape = params.body_shape.clone()
    for index, label in enumerate(model.phenotype_labels):
        body_shape[index] = float(phenotype[label][0].clamp(0, 1))
    n_local = body_shape.shape[0] - len(model.phenotype_labels)
    body_shape[len(model.phenotype_labels):] = torch.as_tensor(
        np.clip(rng.normal(0, 0.1, n_local), -1, 1), dtype=model.dtype)
    face_shape = torch.as_tensor(np.clip(rng.normal(0, 0.12, params.face_shape.shape[0]), -1, 1), dtype=model.dtype)
    hand_shape = torch.as_tensor(np.clip(rng.normal(0, 0.12, params.hand_shape.shape[0]), -1, 1), dtype=model.dtype)
    info = {"age_years": round(float(morphological_age[0]), 2),
            "phenotypes": {label: round(float(body_shape[i]), 4) for i, label in enumerate(model.phenotype_labels)}}
    return params.replace(body_shape=body_shape, face_shape=face_shape, hand_shape=hand_shape), info


# --------------------------------------------------------------------------- body motion
def _resample(params: HumanParams, num_frames: int, rng: np.random.Generator, frame_time: float
              ) -> tuple[HumanParams, float, dict]:
    """A contiguous window of ``num_frames``; shorter sources are slowed down by slerp."""
    length = params.num_frames
    if length >= num_frames:
        start = int(rng.integers(0, length - num_frames + 1))
        return params.frames(list(range(start, start + num_frames))), 1.0 / frame_time, {"start": start, "rate": 1.0}
    times = np.linspace(0.0, length - 1.0, num_frames)
    keys = np.arange(length, dtype=float)
    out = {}
    for name, value in params.tensors().items():
        if value.dim() == 0 or value.shape[0] != length or name in ("body_shape", "face_shape", "hand_shape"):
            out[name] = value
            continue
        array = value.detach().double().numpy()
        if name in ("transl", "expression"):
            flat = array.reshape(length, -1)
            res = np.stack([np.interp(times, keys, flat[:, k]) for k in range(flat.shape[1])], axis=1)
        else:  # rotation vectors (F, ..., 3)
            flat = array.reshape(length, -1, 3)
            res = np.empty((num_frames, flat.shape[1], 3))
            for j in range(flat.shape[1]):
                res[:, j] = Slerp(keys, Rotation.from_rotvec(flat[:, j]))(times).as_rotvec()
        out[name] = torch.as_tensor(res.reshape((num_frames, *array.shape[1:])), dtype=value.dtype)
    rate = (length - 1.0) / max(num_frames - 1.0, 1.0)  # source frames per output frame
    return HumanParams(**out), 1.0 / (rate * frame_time) if length > 1 else 30.0, {"start": 0, "rate": rate}


def sample_body_motion(model: HumanModel, identity: HumanParams, config: SceneConfig, rng: np.random.Generator
                       ) -> tuple[HumanParams, float, dict]:
    """A motion clip (CMU BVH or DeepMimic) retargeted onto this body (mirrored with probability 1/2), a random window
    of one of its continuous stretches (``BvhMotion.continuous_windows``: never across a cut),
    turned to a random heading and put on the floor (y = 0) at the origin."""
    from holocap.model.motion import MotionFileError, read_motion, retarget_bvh

    files = config.resolved_motion_files()
    path = files[int(rng.integers(len(files)))]
    try:
        motion = read_motion(path)
    except MotionFileError as error:
        raise SynthError(str(error)) from error
    stretches = motion.continuous_windows()
    lengths = np.array([stop - start for start, stop in stretches], dtype=float)
    first, last = stretches[int(rng.choice(len(stretches), p=lengths / lengths.sum()))]
    params = retarget_bvh(model, motion, body=identity).frames(list(range(first, last)))
    mirrored = bool(rng.random() < 0.5)
    if mirrored:
        params = model.mirror(params)
    params, fps, window = _resample(params, config.num_frames, rng, motion.frame_time)
    window = {**window, "start": first + window["start"], "stretch": [first, last]}
    params = params.replace(body_shape=identity.body_shape, face_shape=identity.face_shape,
                            hand_shape=identity.hand_shape)
    heading = float(rng.uniform(-math.pi, math.pi))
    turn = Rotation.from_rotvec([0.0, heading, 0.0])
    orient = (turn * Rotation.from_rotvec(params.global_orient.double().numpy())).as_rotvec()
    transl = turn.apply(params.transl.double().numpy())
    transl[:, [0, 2]] -= transl[0, [0, 2]]
    params = params.replace(global_orient=torch.as_tensor(orient, dtype=model.dtype),
                            transl=torch.as_tensor(transl, dtype=model.dtype))
    info = {"motion_file": Path(path).name, "mirrored": mirrored, "heading": heading, **window}
    return params, fps, info


def put_on_floor(model: HumanModel, params: HumanParams) -> tuple[HumanParams, np.ndarray]:
    """Shift the sequence vertically so its lowest vertex touches y = 0; returns the vertices too."""
    with torch.no_grad():
        vertices = model(params).vertices.double().numpy()
    lift = -vertices[..., 1].min()
    transl = params.transl.clone()
    transl[:, 1] += lift
    vertices[..., 1] += lift
    return params.replace(transl=transl), vertices


# --------------------------------------------------------------------------- hands
@lru_cache(maxsize=2)
def _finger_axes(model: HumanModel) -> dict[str, np.ndarray]:
    """Flexion axis per finger joint (rest pose, world-aligned): rotating about it curls the
    finger towards the palm."""
    with torch.no_grad():
        joints = model(model.neutral_params(1)).joints[0].double().numpy()
    index = {b: i for i, b in enumerate(model.bone_labels)}
    axes = {}
    for side in ("L", "R"):
        wrist = joints[index[f"wrist.{side}"]]
        knuckles = np.stack([joints[index[f"finger{k}-1.{side}"]] for k in range(2, 6)])
        along = knuckles.mean(axis=0) - wrist
        across = joints[index[f"finger2-1.{side}"]] - joints[index[f"finger5-1.{side}"]]
        normal = np.cross(along, across)
        normal /= np.linalg.norm(normal)
        thumb_tip = joints[index[f"finger1-3.{side}"]]
        if np.dot(thumb_tip - wrist, normal) < 0:
            normal = -normal
        for finger in range(1, 6):
            for j in range(1, 4):
                bone = f"finger{finger}-{j}.{side}"
                nxt = f"finger{finger}-{j + 1}.{side}" if j < 3 else None
                prev = f"finger{finger}-{j - 1}.{side}" if j > 1 else None
                if nxt is not None:
                    direction = joints[index[nxt]] - joints[index[bone]]
                else:
                    direction = joints[index[bone]] - joints[index[prev]]
                direction /= np.linalg.norm(direction)
                axis = np.cross(direction, normal)
                axes[bone] = axis / np.linalg.norm(axis)
    return axes


def sample_hand_poses(model: HumanModel, num_frames: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Gestures (fist, point, peace, ...) or random relaxed curls, keyframed and interpolated."""
    axes = _finger_axes(model)
    names = list(GESTURES)
    result, info = [], {}
    for side, labels in (("L", model.left_hand_joint_labels), ("R", model.right_hand_joint_labels)):
        num_keys = max(2, num_frames // 20 + 2)
        key_times = np.sort(np.concatenate([[0, num_frames - 1], rng.uniform(0, num_frames - 1, num_keys - 2)]))
        curls, chosen = [], []
        for _ in range(num_keys):
            if rng.random() < 0.4:
                curl = rng.uniform(0.0, 0.8, 5)
                chosen.append("random")
            else:
                name = names[int(rng.integers(len(names)))]
                curl = np.clip(np.asarray(GESTURES[name]) + rng.normal(0, 0.08, 5), 0, 1)
                chosen.append(name)
            curls.append(curl)
        curls = np.asarray(curls)
        frames = np.arange(num_frames)
        curl_t = np.stack([np.interp(frames, key_times, curls[:, k]) for k in range(5)], axis=1)
        spread = rng.normal(0, 0.06, 5)
        pose = np.zeros((num_frames, len(labels), 3))
        for j, label in enumerate(labels):
            if not label.startswith("finger"):
                continue
            finger, joint = int(label[6]), int(label[8])
            scale = {1: 1.1, 2: 1.4, 3: 1.0}[joint] if finger > 1 else {1: 0.5, 2: 0.7, 3: 0.8}[joint]
            pose[:, j] = (curl_t[:, finger - 1] * scale)[:, None] * axes[label]
            if joint == 1 and finger > 1:
                pose[:, j, :] += spread[finger - 1] * np.cross(axes[label], [0.0, 1.0, 0.0]) * 0.5
        result.append(torch.as_tensor(pose, dtype=model.dtype))
        info[f"gestures_{side}"] = chosen
    return result[0], result[1], info


# --------------------------------------------------------------------------- face
def sample_face(model: HumanModel, num_frames: int, fps: float, rng: np.random.Generator
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """Expression (sparse ARKit activations and blends, keyframed), blinks, gaze and tongue."""
    labels = model.expression_labels
    E = len(labels)
    frames = np.arange(num_frames)
    seconds = frames / fps
    candidates = [i for i, l in enumerate(labels) if not l.startswith(("eyeBlink", "tongue", "eyeLook"))]

    def sparse_expression():
        e = np.zeros(E)
        for i in rng.choice(candidates, size=int(rng.integers(1, 5)), replace=False):
            e[i] = rng.uniform(0.2, 1.0)
            label = labels[i]
            for a, b in (("Left", "Right"), ("Right", "Left")):
                if label.endswith(a) and rng.random() < 0.7 and label[:-len(a)] + b in labels:
                    e[labels.index(label[:-len(a)] + b)] = e[i] * rng.uniform(0.8, 1.0)
        return e

    num_keys = max(2, int(seconds[-1] / 0.8) + 2)
    key_times = np.linspace(0, num_frames - 1, num_keys)
    keys = []
    for _ in range(num_keys):
        if rng.random() < 0.2:
            keys.append(np.zeros(E))
        elif rng.random() < 0.3:
            w = rng.uniform(0.2, 0.8)
            keys.append(w * sparse_expression() + (1 - w) * sparse_expression())
        else:
            keys.append(sparse_expression())
    keys = np.asarray(keys)
    expression = np.stack([np.interp(frames, key_times, keys[:, k]) for k in range(E)], axis=1)
    # Blinks: a Poisson process (~0.3/s) plus a 5% chance of a blink at any single frame.
    duration = max(seconds[-1], 1e-3)
    blink_times = list(rng.uniform(0, duration, rng.poisson(0.3 * duration)))
    if rng.random() < 0.05 * num_frames ** 0.5:
        blink_times.append(float(rng.uniform(0, duration)))
    blink = np.zeros(num_frames)
    for tb in blink_times:
        blink = np.maximum(blink, np.clip(1.0 - np.abs(seconds - tb) / 0.1, 0, 1))
    squint = rng.uniform(0, 0.3)
    for side in ("Left", "Right"):
        name = f"eyeBlink{side}"
        if name in labels:
            expression[:, labels.index(name)] = np.maximum(blink, squint)
    # Gaze: fixations changing ~1/s; conjugate, small vergence.
    fixation_times = np.sort(rng.uniform(0, duration, rng.poisson(1.0 * duration)))
    gaze_keys = rng.uniform([-0.3, -0.45], [0.25, 0.45], (len(fixation_times) + 1, 2))
    which = np.searchsorted(fixation_times, seconds)
    pitch, yaw = gaze_keys[which, 0], gaze_keys[which, 1]
    vergence = rng.uniform(0, 0.05)
    eye_pose = np.zeros((num_frames, 2, 3))
    for e, sign in ((0, -1.0), (1, 1.0)):
        eye_pose[:, e] = Rotation.from_euler("YX", np.stack([yaw + sign * vergence, pitch], 1)).as_rotvec()
    tongue = np.zeros((num_frames, len(model.tongue_joint_labels), 3))
    tongue_out = bool(rng.random() < 0.15)
    if tongue_out:
        if "tongueOut" in labels:
            expression[:, labels.index("tongueOut")] = np.interp(frames, key_times, rng.uniform(0.3, 1.0, num_keys))
        if "jawOpen" in labels:
            jaw = labels.index("jawOpen")
            expression[:, jaw] = np.maximum(expression[:, jaw], 0.35)
        tongue_keys = rng.normal(0, 0.2, (num_keys, tongue.shape[1], 3))
        for j in range(tongue.shape[1]):
            for a in range(3):
                tongue[:, j, a] = np.interp(frames, key_times, tongue_keys[:, j, a])
    info = {"blinks": len(blink_times), "tongue_out": tongue_out}
    as_tensor = lambda a: torch.as_tensor(a, dtype=model.dtype)  # noqa: E731
    return as_tensor(np.clip(expression, 0, 1)), as_tensor(eye_pose), as_tensor(tongue), info


# --------------------------------------------------------------------------- appearance
def _srgb_to_linear(c):
    c = np.asarray(c, dtype=float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _hex(h: str) -> np.ndarray:
    return np.array([int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4)])


def _random_colour(rng, saturation=(0.1, 0.9), value=(0.08, 0.9)):
    rgb = colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*saturation), rng.uniform(*value))
    return tuple(float(x) for x in _srgb_to_linear(rgb))


def _pattern_spec(rng, colour=None, scale=(2.0, 20.0)):
    a = colour if colour is not None else _random_colour(rng)
    b = _random_colour(rng)
    return {"pattern": PATTERNS[int(rng.integers(len(PATTERNS)))], "colour_a": tuple(a), "colour_b": b,
            "scale": float(rng.uniform(*scale)), "roughness": float(rng.uniform(0.4, 0.95))}


def sample_appearance(regions: MeshRegions, rng: np.random.Generator) -> dict:
    """Skin tone (Monk scale, interpolated), skin material with subsurface scattering, clothing
    regions with colours and patterns, optional hair cap, brows, lips, iris colour."""
    position = rng.uniform(0, len(MONK_SKIN_TONES) - 1)
    low = int(math.floor(position))
    high = min(low + 1, len(MONK_SKIN_TONES) - 1)
    frac = position - low
    srgb = (1 - frac) * _hex(MONK_SKIN_TONES[low]) + frac * _hex(MONK_SKIN_TONES[high])
    srgb = np.clip(srgb * rng.uniform(0.9, 1.05) * (1 + rng.normal(0, 0.03, 3)), 0, 1)
    skin = _srgb_to_linear(srgb)
    hair_colour = HAIR_COLOURS[int(rng.integers(len(HAIR_COLOURS)))]
    clothing = {"sleeves": ["none", "short", "long"][int(rng.integers(3))],
                "legs": ["short", "long"][int(rng.random() < 0.7)],
                "shoes": bool(rng.random() < 0.85), "hair": bool(rng.random() < 0.8),
                "hairline": float(rng.uniform(0.03, 0.07))}
    materials = {
        "top": _pattern_spec(rng), "bottom": _pattern_spec(rng), "shoes": _pattern_spec(rng, scale=(5, 30)),
        "hair": {"pattern": "noise", "colour_a": hair_colour, "colour_b": tuple(np.asarray(hair_colour) * 0.6),
                 "scale": 60.0, "roughness": 0.45},
        "brows": {"pattern": "plain", "colour_a": tuple(np.asarray(hair_colour) * 0.7 + 0.004),
                  "colour_b": hair_colour, "roughness": 0.6},
        "lips": {"pattern": "plain", "colour_a": tuple(skin * np.array([0.75, 0.45, 0.45])), "colour_b": tuple(skin),
                 "roughness": 0.35},
    }
    return {"skin_rgb": tuple(float(x) for x in skin), "skin_tone_index": float(position),
            "skin_roughness": float(rng.uniform(0.35, 0.6)), "subsurface": float(rng.uniform(0.1, 0.4)),
            "iris_rgb": IRIS_COLOURS[int(rng.integers(len(IRIS_COLOURS)))], "clothing": clothing,
            "materials": materials}


def appearance_arrays(regions: MeshRegions, appearance: dict) -> dict:
    """The per-face/per-vertex arrays the renderer needs, added to an appearance spec."""
    return {**appearance, "face_region": regions.face_regions(appearance["clothing"]),
            "eye_dir": regions.eye_dir, "face_part": regions.face_part}


# --------------------------------------------------------------------------- cameras
def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV R, t for a camera at ``centre`` looking at ``target`` (y-up world), rolled by ``roll``."""
    z = target - centre
    z /= np.linalg.norm(z)
    down = np.array([0.0, -1.0, 0.0])
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = math.cos(roll), math.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    return R, -R @ centre


def sample_rig(vertices: np.ndarray, config: SceneConfig, rng: np.random.Generator,
               head_mask: np.ndarray | None = None, face_forward: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """1–8 cameras framing the subject over the whole sequence: random focal length (20–85 mm
    full-frame equivalent), orientation of the frame, azimuth, elevation, distance and roll.
    With ``config.closeup_probability`` a camera frames the head and shoulders (``head_mask``
    vertices) from within 60° of the face's forward direction (``face_forward``) instead.

    Returns K (C,3,3), R (F,C,3,3), t (F,C,3), image_size (C,2), info.
    """
    F = vertices.shape[0]
    C = config.num_views
    body_points = vertices[:, :: max(1, vertices.shape[1] // 2000)].reshape(-1, 3)
    base_azimuth = rng.uniform(0, 2 * math.pi)
    ring = rng.random() < 0.5
    K = np.zeros((C, 3, 3))
    R = np.zeros((F, C, 3, 3))
    t = np.zeros((F, C, 3))
    sizes = np.zeros((C, 2), dtype=np.int64)
    cams = []
    for c in range(C):
        aspect_kind = config.aspect if config.aspect != "random" else ["landscape", "portrait", "square"][
            int(rng.choice(3, p=[0.45, 0.45, 0.1]))]
        ratio = ASPECTS[aspect_kind][int(rng.integers(len(ASPECTS[aspect_kind])))]
        short = config.resolution
        width, height = (int(round(short * ratio)), short) if ratio >= 1 else (short, int(round(short / ratio)))
        focal_mm = float(rng.uniform(20.0, 85.0))
        f = focal_mm / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)
        K[c] = [[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]
        sizes[c] = (width, height)
        closeup = head_mask is not None and rng.random() < config.closeup_probability
        points = vertices[:, head_mask].reshape(-1, 3) if closeup else body_points
        lo, hi = points.min(0), points.max(0)
        target0 = (lo + hi) / 2
        azimuth = base_azimuth + (2 * math.pi * c / C + rng.normal(0, 0.2) if ring else rng.uniform(0, 2 * math.pi))
        elevation = rng.uniform(math.radians(-8), math.radians(30))
        if closeup and face_forward is not None:
            azimuth = math.atan2(face_forward[0], face_forward[2]) + rng.uniform(-0.6, 0.6)
            elevation = math.asin(float(np.clip(face_forward[1], -0.5, 0.5))) + rng.uniform(-0.15, 0.15)
        roll = rng.normal(0, math.radians(2))
        target = target0 + rng.normal(0, 0.05, 3) * (hi - lo)
        direction = np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                              math.cos(elevation) * math.cos(azimuth)])
        fill = rng.uniform(*config.fill) * (0.8 if closeup else 1.0)
        distance = 3.0
        for _ in range(6):
            Rc, tc = _look_at(target + distance * direction, target, roll)
            cam = points @ Rc.T + tc
            if (cam[:, 2] < 0.3).any():
                distance *= 1.5
                continue
            u = cam[:, 0] / cam[:, 2] * f
            v = cam[:, 1] / cam[:, 2] * f
            need = max(np.abs(u).max() / (width / 2), np.abs(v).max() / (height / 2)) / fill
            distance *= need
        Rc, tc = _look_at(target + distance * direction, target, roll)
        centre = target + distance * direction
        if centre[1] < 0.1:  # never below the floor
            centre[1] = 0.1
            Rc, tc = _look_at(centre, target, roll)
        for frame in range(F):
            R[frame, c], t[frame, c] = Rc, -Rc @ centre
        cams.append({"focal_mm_equivalent": round(focal_mm, 2), "aspect": aspect_kind,
                     "framing": "closeup" if closeup else "body",
                     "distance_m": round(float(distance), 3), "centre": [round(float(x), 4) for x in centre]})
        if config.camera_jitter and F > 1:
            rotation = np.cumsum(rng.normal(0, math.radians(0.15), (F, 3)), axis=0)
            shake = np.cumsum(rng.normal(0, 0.003, (F, 3)), axis=0)
            for frame in range(F):
                Rf = Rotation.from_rotvec(rotation[frame]).as_matrix() @ Rc
                R[frame, c], t[frame, c] = Rf, -Rf @ (centre + shake[frame])
    return K, R, t, sizes, {"ring": bool(ring), "cameras": cams}


# --------------------------------------------------------------------------- environment
def sample_environment(vertices: np.ndarray, camera_centres: np.ndarray, config: SceneConfig,
                       rng: np.random.Generator, distractor_box: np.ndarray | None = None) -> dict:
    """Sun + sky (single-scattering Nishita model), 1–3 area lights, floor and wall planes with
    procedural textures, a few box occluders kept clear of the subject and the cameras."""
    lo, hi = vertices.reshape(-1, 3).min(0), vertices.reshape(-1, 3).max(0)
    centre = (lo + hi) / 2
    warm = rng.uniform(0, 1)
    sun = {"elevation": float(rng.uniform(0.15, 1.4)), "azimuth": float(rng.uniform(0, 2 * math.pi)),
           "strength": float(rng.uniform(0.5, 5.0)),
           "colour": (1.0, float(0.85 + 0.15 * warm), float(0.7 + 0.3 * warm)), "angle": float(rng.uniform(0.01, 0.2))}
    area_lights = []
    for _ in range(int(rng.integers(1, 4))):
        angle = rng.uniform(0, 2 * math.pi)
        radius = rng.uniform(1.5, 4.0)
        area_lights.append({
            "position": (float(centre[0] + radius * math.sin(angle)), float(rng.uniform(1.5, 3.5)),
                         float(centre[2] + radius * math.cos(angle))),
            "target": tuple(float(x) for x in centre), "power": float(rng.uniform(100, 1200)),
            "size": float(rng.uniform(0.5, 2.0)), "colour": _random_colour(rng, (0.0, 0.25), (0.9, 1.0))})
    reach = float(np.linalg.norm(camera_centres[:, [0, 2]] - centre[[0, 2]], axis=1).max())
    room = reach + float(rng.uniform(0.5, 3.0))
    wall_height = float(rng.uniform(2.8, 5.0))
    planes = [{"centre": (float(centre[0]), -0.05, float(centre[2])), "size": (4 * room, 0.1, 4 * room), "yaw": 0.0,
               "material": _pattern_spec(rng, scale=(0.5, 8.0))}]
    yaw0 = rng.uniform(0, 2 * math.pi)
    for k in range(4):
        if rng.random() < 0.6:
            yaw = yaw0 + k * math.pi / 2
            offset = np.array([math.sin(yaw), 0.0, math.cos(yaw)]) * room
            planes.append({"centre": (float(centre[0] + offset[0]), wall_height / 2, float(centre[2] + offset[2])),
                           "size": (2 * room, wall_height, 0.1), "yaw": float(yaw),
                           "material": _pattern_spec(rng, scale=(0.5, 8.0))})
    occluders = []
    for _ in range(int(rng.integers(0, config.max_occluders + 1))):
        for _attempt in range(10):
            size = rng.uniform([0.2, 0.2, 0.2], [0.7, 1.1, 0.7])
            angle = rng.uniform(0, 2 * math.pi)
            radius = rng.uniform(0.6, max(1.0, 0.6 * reach))
            position = centre + radius * np.array([math.sin(angle), 0.0, math.cos(angle)])
            position[1] = size[1] / 2
            half = np.linalg.norm(size[[0, 2]]) / 2
            clear_subject = (np.abs(position[[0, 2]] - centre[[0, 2]]) - (hi - lo)[[0, 2]] / 2 - half > 0.1).any()
            clear_cameras = (np.linalg.norm(camera_centres[:, [0, 2]] - position[[0, 2]], axis=1) > half + 0.5).all()
            clear_distractor = distractor_box is None or (
                np.abs(position[[0, 2]] - distractor_box.mean(0)[[0, 2]]) > half + 0.4).any()
            if clear_subject and clear_cameras and clear_distractor:
                occluders.append({"centre": tuple(float(x) for x in position), "size": tuple(float(x) for x in size),
                                  "yaw": float(rng.uniform(0, math.pi)), "material": _pattern_spec(rng)})
                break
    return {"sun": sun, "sky_strength": float(rng.uniform(0.1, 1.0)), "area_lights": area_lights,
            "planes": planes, "occluders": occluders, "render_seed": int(rng.integers(2**31)),
            "exposure_key": float(rng.uniform(0.6, 0.85))}


# --------------------------------------------------------------------------- the whole scene
def _streams(seed: int) -> dict[str, np.random.Generator]:
    names = ["identity", "body", "hands", "face", "appearance", "cameras", "environment", "distractor"]
    children = np.random.SeedSequence(int(seed)).spawn(len(names))
    return {name: np.random.default_rng(child) for name, child in zip(names, children)}


def _person(model, config, streams, num_frames):
    identity, identity_info = sample_identity(model, streams["identity"])
    params, fps, motion_info = sample_body_motion(model, identity, config, streams["body"])
    left, right, hand_info = sample_hand_poses(model, num_frames, streams["hands"])
    expression, eye_pose, tongue, face_info = sample_face(model, num_frames, fps, streams["face"])
    params = params.replace(left_hand_pose=left, right_hand_pose=right, expression=expression, eye_pose=eye_pose,
                            tongue=tongue)
    params, vertices = put_on_floor(model, params)
    return params, vertices, fps, {**identity_info, **motion_info, **hand_info, **face_info}


def face_forward(vertices: np.ndarray, regions: MeshRegions) -> np.ndarray:
    """The face's forward direction (unit, world) for one frame's vertices: the rest pose's +z turned
    by the best rigid fit (Kabsch) of the head's vertices from the rest pose to this frame."""
    head = regions.vertex_part == PART_LABELS.index("head")
    rest = regions.rest_vertices[head]
    posed = np.asarray(vertices, dtype=np.float64)[head]
    a, b = rest - rest.mean(0), posed - posed.mean(0)
    u, _, vt = np.linalg.svd(b.T @ a)
    rotation = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return rotation @ np.array([0.0, 0.0, 1.0])


def sample_scene(model: HumanModel, regions: MeshRegions, seed: int, config: SceneConfig) -> SceneSpec:
    """Sample one scene; the same (seed, config) always gives the same scene."""
    config.validate()
    streams = _streams(seed)
    params, vertices, fps, info = _person(model, config, streams, config.num_frames)
    head_mask = np.isin(regions.vertex_part, [PART_LABELS.index("head"), PART_LABELS.index("neck")])
    K, R, t, sizes, rig_info = sample_rig(vertices, config, streams["cameras"], head_mask,
                                          face_forward(vertices[0], regions))
    centres = np.einsum("cji,cj->ci", R[0], -t[0])
    distractor_params = distractor_appearance = None
    distractor_box = None
    d_rng = streams["distractor"]
    if d_rng.random() < config.distractor_probability:
        sub = {k: np.random.default_rng(s) for k, s in
               zip(["identity", "body", "hands", "face"], np.random.SeedSequence(int(d_rng.integers(2**31))).spawn(4))}
        d_params, d_vertices, _, _ = _person(model, config, sub, config.num_frames)
        lo, hi = vertices.reshape(-1, 3).min(0), vertices.reshape(-1, 3).max(0)
        for _ in range(10):
            angle = d_rng.uniform(0, 2 * math.pi)
            radius = d_rng.uniform(1.2, 3.0)
            shift = (lo + hi) / 2 + radius * np.array([math.sin(angle), 0.0, math.cos(angle)])
            shift[1] = 0.0
            box = np.stack([d_vertices.reshape(-1, 3).min(0), d_vertices.reshape(-1, 3).max(0)]) + shift
            half = (box[1] - box[0])[[0, 2]] / 2
            mid = box.mean(0)
            clear_cameras = (np.abs(centres[:, [0, 2]] - mid[[0, 2]]) - half > 0.4).any(axis=1).all()
            clear_subject = (np.abs(mid[[0, 2]] - (lo + hi)[[0, 2]] / 2) - half - (hi - lo)[[0, 2]] / 2 > 0.1).any()
            if clear_cameras and clear_subject:
                transl = d_params.transl.clone()
                transl += torch.as_tensor(shift, dtype=transl.dtype)
                distractor_params = d_params.replace(transl=transl)
                distractor_appearance = sample_appearance(regions, d_rng)
                distractor_box = box
                break
    environment = sample_environment(vertices, centres, config, streams["environment"], distractor_box)
    appearance = sample_appearance(regions, streams["appearance"])
    info = {**info, "rig": rig_info, "distractor": distractor_params is not None}
    return SceneSpec(seed=int(seed), params=params, K=K, R=R, t=t, image_size=sizes, appearance=appearance,
                     environment=environment, fps=float(fps), info=info, distractor_params=distractor_params,
                     distractor_appearance=distractor_appearance)
