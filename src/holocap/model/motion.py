"""Motion-capture poses for the model: a BVH reader, a DeepMimic clip reader and retargeting of CMU mocap onto `HumanModel`.

``read_bvh(path)`` parses a BVH file into `BvhMotion` (hierarchy, frame time, per-joint Euler
rotations and the root's translation). ``retarget_bvh(model, motion)`` turns it into
`HumanParams` over the same frames by matching bone *directions*: for each mapped bone (see
`CMU_TO_MAKEHUMAN`) the model bone is turned so that it points where the source bone points,
with the twist about the bone taken from the source. ``load_pose_library`` does that for a
directory of files (plus mirrored copies) and ``split_by_trial`` holds whole trials out.

Conventions (docs/MOTION.md): BVH rotation channels compose in the order they are listed
(``Zrotation Yrotation Xrotation`` is R = Rz·Ry·Rx, degrees); a joint's world rotation is its
parent's times its own, and its head sits at the parent's head plus the parent's world
rotation applied to its OFFSET. The CMU (Hahne) files are y-up with the subject's left at +x
and facing +z in the rest pose, i.e. the model's axes, so ``BVH_TO_MODEL`` is the identity.
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from holocap.model.human_model import HumanModel
from holocap.model.params import PARAM_GROUP_BY_NAME, HumanParams

ROTATION_CHANNELS = {"Xrotation": "X", "Yrotation": "Y", "Zrotation": "Z"}
POSITION_CHANNELS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}
# Source axes -> model axes. Hahne's CMU conversion is already y-up, left = +x, facing +z.
BVH_TO_MODEL = np.eye(3)
# CMU's ASF length unit is 1/0.45 inch; the BVH conversion kept it. Only reported: the root's
# translation is scaled by the leg-length ratio, which also absorbs a subject's size.
CMU_UNIT_METRES = 0.0254 / 0.45
END_SITE_SUFFIX = "_end"


class MotionFileError(ValueError):
    """A motion file that cannot be read; the message names the file and the problem."""


@dataclass
class BvhMotion:
    """One BVH file. End Sites are kept as joints named ``<parent>_end`` with no channels.

    Attributes:
        path: the file read.
        joint_names: (J,) joint names in file order (parents before children).
        parents: (J,) index of each joint's parent, -1 for the root.
        offsets: (J, 3) rest offset of each joint from its parent, file units.
        rotation_orders: (J,) the rotation channels' axes in file order, e.g. "ZYX"; "" if none.
        frame_time: seconds between frames.
        euler_degrees: (F, J, 3) rotation channel values per joint in ``rotation_orders`` order
            (zeros for joints without rotation channels).
        root_translation: (F, 3) the root's position channels (x, y, z), file units.
    """

    path: Path
    joint_names: list[str]
    parents: list[int]
    offsets: np.ndarray
    rotation_orders: list[str]
    frame_time: float
    euler_degrees: np.ndarray
    root_translation: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.euler_degrees.shape[0])

    def index(self, joint: str) -> int:
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise MotionFileError(f"{self.path}: no joint '{joint}' in the hierarchy") from None

    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) each joint's rotation relative to its parent."""
        frames, joints = self.euler_degrees.shape[:2]
        matrices = np.broadcast_to(np.eye(3), (frames, joints, 3, 3)).copy()
        for joint, order in enumerate(self.rotation_orders):
            if order:
                # Upper-case axes are intrinsic: R = R_first · R_second · R_third, as BVH composes channels.
                matrices[:, joint] = Rotation.from_euler(order, self.euler_degrees[:, joint, :len(order)],
                                                         degrees=True).as_matrix()
        return matrices

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint heads in the rest pose (all rotations zero, root at its OFFSET), model axes."""
        positions = np.zeros((len(self.parents), 3))
        for joint, parent in enumerate(self.parents):
            positions[joint] = self.offsets[joint] + (positions[parent] if parent >= 0 else 0.0)
        return positions @ BVH_TO_MODEL.T

    def continuous_windows(self, cut_factor: float = 6.0, min_cut_fraction: float = 0.05) -> list[tuple[int, int]]:
        """[start, stop) frame ranges without a cut, in order.

        A file may join separate takes or windows of one take (the CMU samples of
        ``../shared/data/cmu_bvh_samples`` hold three windows each, far apart in time): a cut is a
        frame step whose mean joint displacement exceeds ``cut_factor`` × the file's median step
        and ``min_cut_fraction`` of the skeleton's rest height. Played across a cut, a clip
        teleports the person, which no video shows.
        """
        if self.num_frames < 2:
            return [(0, self.num_frames)]
        _, positions = self.forward_kinematics()
        steps = np.linalg.norm(np.diff(positions, axis=0), axis=-1).mean(-1)  # (F − 1,)
        rest = self.rest_positions()
        height = float(np.ptp(rest[:, 1])) or 1.0
        cuts = np.flatnonzero(steps > max(cut_factor * float(np.median(steps)), min_cut_fraction * height)) + 1
        bounds = [0, *cuts.tolist(), self.num_frames]
        return [(start, stop) for start, stop in zip(bounds[:-1], bounds[1:])]

    def forward_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (F, J, 3, 3) and head positions (F, J, 3), in model axes and file units."""
        local = self.local_rotations()
        rotations, positions = np.empty_like(local), np.empty(local.shape[:2] + (3,))
        for joint, parent in enumerate(self.parents):
            if parent < 0:
                rotations[:, joint] = local[:, joint]
                positions[:, joint] = self.offsets[joint] + self.root_translation
            else:
                rotations[:, joint] = rotations[:, parent] @ local[:, joint]
                positions[:, joint] = positions[:, parent] + rotations[:, parent] @ self.offsets[joint]
        # A change of axes conjugates rotations and maps positions.
        return BVH_TO_MODEL @ rotations @ BVH_TO_MODEL.T, positions @ BVH_TO_MODEL.T


def read_bvh(path: str | Path) -> BvhMotion:
    """Parse a BVH file; raise MotionFileError naming the file and the problem when it is malformed."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise MotionFileError(f"{path}: cannot read the file ({error})") from error
    match = re.search(r"^\s*MOTION\s*$", text, flags=re.MULTILINE)
    if match is None:
        raise MotionFileError(f"{path}: no MOTION section")
    hierarchy_line_count = text[:match.start()].count("\n")
    names, parents, offsets, channels = _parse_hierarchy(path, text[:match.start()])
    euler, root_translation, frame_time = _parse_motion(path, text[match.end():], channels,
                                                        first_line=hierarchy_line_count + 2)
    orders = ["".join(ROTATION_CHANNELS[c] for c in joint_channels if c in ROTATION_CHANNELS)
              for joint_channels in channels]
    return BvhMotion(path, names, parents, np.array(offsets, dtype=np.float64), orders, frame_time, euler,
                     root_translation)


def _parse_hierarchy(path: Path, text: str) -> tuple[list[str], list[int], list[list[float]], list[list[str]]]:
    """Joint names, parents, offsets and channel names, in file order (End Sites included)."""
    tokens = text.split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise MotionFileError(f"{path}: the file does not start with HIERARCHY")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    open_joints: list[int] = []  # the joints whose braces are open, innermost last
    position = 1

    def take(count: int) -> list[str]:
        nonlocal position
        if position + count > len(tokens):
            raise MotionFileError(f"{path}: the HIERARCHY section ends early")
        taken = tokens[position:position + count]
        position += count
        return taken

    while position < len(tokens):
        keyword = take(1)[0]
        if keyword in ("ROOT", "JOINT") or (keyword == "End" and tokens[position:position + 1] == ["Site"]):
            if keyword == "ROOT" and names:
                raise MotionFileError(f"{path}: more than one ROOT")
            if keyword != "ROOT" and not open_joints:
                raise MotionFileError(f"{path}: {keyword} outside the ROOT's braces")
            parent = open_joints[-1] if open_joints else -1
            name = take(1)[0] if keyword != "End" else names[parent] + END_SITE_SUFFIX
            if keyword == "End":
                take(1)  # "Site"
            if take(1) != ["{"]:
                raise MotionFileError(f"{path}: expected '{{' after {keyword} {name}")
            names.append(name)
            parents.append(parent)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            open_joints.append(len(names) - 1)
        elif keyword == "OFFSET" and open_joints:
            values = take(3)
            try:
                offsets[open_joints[-1]] = [float(v) for v in values]
            except ValueError:
                raise MotionFileError(f"{path}: OFFSET of {names[open_joints[-1]]} is not 3 numbers: "
                                      f"{' '.join(values)}") from None
        elif keyword == "CHANNELS" and open_joints:
            joint = open_joints[-1]
            count_text = take(1)[0]
            if not count_text.isdigit():
                raise MotionFileError(f"{path}: CHANNELS of {names[joint]} has no count: {count_text}")
            joint_channels = take(int(count_text))
            for channel in joint_channels:
                if channel not in ROTATION_CHANNELS and channel not in POSITION_CHANNELS:
                    raise MotionFileError(f"{path}: unknown channel '{channel}' on joint {names[joint]}")
                if channel in POSITION_CHANNELS and parents[joint] >= 0:
                    raise MotionFileError(f"{path}: position channel '{channel}' on non-root joint "
                                          f"{names[joint]} is not supported")
            if len(set(joint_channels)) != len(joint_channels):
                raise MotionFileError(f"{path}: repeated channel on joint {names[joint]}")
            channels[joint] = joint_channels
        elif keyword == "}" and open_joints:
            open_joints.pop()
        else:
            raise MotionFileError(f"{path}: unexpected '{keyword}' in the HIERARCHY section")
    if not names:
        raise MotionFileError(f"{path}: the HIERARCHY section has no ROOT")
    if open_joints:
        raise MotionFileError(f"{path}: unbalanced braces in the HIERARCHY section")
    return names, parents, offsets, channels


def _parse_motion(path: Path, text: str, channels: list[list[str]],
                  first_line: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(F, J, 3) Euler degrees, (F, 3) root translation and the frame time of the MOTION section."""
    lines = text.strip("\n").split("\n")
    frames_match = re.fullmatch(r"\s*Frames:\s*(\d+)\s*", lines[0]) if lines else None
    if frames_match is None:
        raise MotionFileError(f"{path}: line {first_line}: expected 'Frames: <count>' after MOTION")
    time_match = re.fullmatch(r"\s*Frame Time:\s*(\S+)\s*", lines[1]) if len(lines) > 1 else None
    try:
        frame_time = float(time_match.group(1)) if time_match else float("nan")
    except ValueError:
        frame_time = float("nan")
    if not frame_time > 0:
        raise MotionFileError(f"{path}: line {first_line + 1}: expected 'Frame Time: <seconds>' (positive)")
    frame_lines = [(first_line + 2 + i, line) for i, line in enumerate(lines[2:]) if line.strip()]
    declared = int(frames_match.group(1))
    if len(frame_lines) != declared:
        raise MotionFileError(f"{path}: 'Frames: {declared}' but {len(frame_lines)} frame lines follow")

    channel_count = sum(len(c) for c in channels)
    values = np.empty((declared, channel_count))
    for row, (line_number, line) in enumerate(frame_lines):
        numbers = line.split()
        if len(numbers) != channel_count:
            raise MotionFileError(f"{path}: line {line_number}: {len(numbers)} values, the HIERARCHY declares "
                                  f"{channel_count} channels")
        try:
            values[row] = [float(n) for n in numbers]
        except ValueError:
            raise MotionFileError(f"{path}: line {line_number}: not all values are numbers") from None

    euler = np.zeros((declared, len(channels), 3))
    root_translation = np.zeros((declared, 3))
    column = 0
    for joint, joint_channels in enumerate(channels):
        rotation_slot = 0
        for channel in joint_channels:
            if channel in POSITION_CHANNELS:
                root_translation[:, POSITION_CHANNELS[channel]] = values[:, column]
            else:
                euler[:, joint, rotation_slot] = values[:, column]
                rotation_slot += 1
            column += 1
    return euler, root_translation, frame_time


# ------------------------------------------------------------------------- DeepMimic clips
# pybullet_data's DeepMimic clips (data/motions/humanoid3d_*.txt, Peng et al. 2018): continuous
# motions at 16-60 fps (walk, run, jump, kick, punch, dances, spins, cartwheel ...) on a
# 13-joint humanoid, which the CMU samples, cut into 5-frame windows, cannot give.
# A clip is read into a `BvhMotion` whose skeleton carries the CMU joint names that
# `CMU_TO_MAKEHUMAN` maps, so retargeting, continuous windows and mirroring apply unchanged.
# No library reads this format; it is a JSON object {"Loop": ..., "Frames": [[44 numbers], ...]},
# each frame: duration, root position (3), then quaternions (w, x, y, z) of root, chest, neck,
# right hip, a right knee angle, right ankle, right shoulder, a right elbow angle, and the left
# hip, knee, ankle, shoulder, elbow (pybullet_envs/deep_mimic/env/humanoid_pose_interpolator.py).
DEEPMIMIC_VALUES_PER_FRAME = 44
# The humanoid's axes (pybullet_data/humanoid/humanoid.urdf): y up, facing +x, its right at +z;
# turning by -90 deg about y gives the model's (facing +z, left at +x).
DEEPMIMIC_TO_MODEL = Rotation.from_euler("y", -90.0, degrees=True).as_matrix()
# humanoid.urdf's joint origins are in units that pybullet loads at globalScaling 0.25 (metres).
_URDF_METRES = 0.25


def _deepmimic_side(side: str, sign: float, hip: int, knee: int, ankle: int, shoulder: int, elbow: int):
    """One side's leg and arm (``sign``: +1 right, at +z; -1 left), rows of `_DEEPMIMIC_SKELETON`."""
    return (
        (f"{side}UpLeg", "Hips", (0.0, 0.0, sign * 0.339548), tuple(range(hip, hip + 4))),
        (f"{side}Leg", f"{side}UpLeg", (0.0, -1.686184, 0.0), (knee,)),
        (f"{side}Foot", f"{side}Leg", (0.0, -1.63948, 0.0), tuple(range(ankle, ankle + 4))),
        (f"{side}ToeBase", f"{side}Foot", (0.44, -0.18, 0.0), ()),  # the foot box's ball, near its front
        (f"{side}Shoulder", "Spine1", (-0.0962, 0.526212, sign * 0.2), ()),  # the clavicle's inner end
        (f"{side}Arm", f"{side}Shoulder", (0.0, 0.0, sign * 0.53244), tuple(range(shoulder, shoulder + 4))),
        (f"{side}ForeArm", f"{side}Arm", (0.0, -1.099152, 0.0), (elbow,)),
        (f"{side}Hand", f"{side}ForeArm", (0.0, -1.035788, 0.0), ()),  # the wrist, rigid
        (f"{side}HandIndex1", f"{side}Hand", (0.0, -0.32, 0.0), ()),  # the hand sphere's far side
    )


# name, parent, offset from the parent (URDF units, the humanoid's axes), the frame columns of the
# joint's rotation: 4 for a quaternion, 1 for a revolute angle about z, none for a rigid joint.
# Joints the humanoid lacks (LowerBack, Neck, the head's and hand's ends, the clavicles, the toes)
# are rigid points placed on its segments, so that every mapped source segment has a direction.
_DEEPMIMIC_SKELETON: tuple[tuple[str, str | None, tuple[float, float, float], tuple[int, ...]], ...] = (
    ("Hips", None, (0.0, 0.0, 0.0), (4, 5, 6, 7)),
    ("LowerBack", "Hips", (0.0, 0.0, 0.0), ()),
    ("Spine", "LowerBack", (0.0, 0.944604, 0.0), (8, 9, 10, 11)),  # the chest joint
    ("Spine1", "Spine", (0.0, 0.447788, 0.0), ()),  # half-way to the neck joint
    ("Neck", "Spine1", (0.0, 0.0, 0.0), ()),
    ("Neck1", "Neck", (0.0, 0.447788, 0.0), (12, 13, 14, 15)),  # the neck joint
    ("Head", "Neck1", (0.0, 0.35, 0.0), ()),  # the head sphere's centre is 0.7 above the neck joint
    ("Head" + END_SITE_SUFFIX, "Head", (0.0, 0.76, 0.0), ()),  # its top (radius 0.41)
    *_deepmimic_side("Right", 1.0, hip=16, knee=20, ankle=21, shoulder=25, elbow=29),
    *_deepmimic_side("Left", -1.0, hip=30, knee=34, ankle=35, shoulder=39, elbow=43),
)


def read_deepmimic(path: str | Path) -> BvhMotion:
    """A DeepMimic clip (pybullet_data ``data/motions/humanoid3d_*.txt``) as a `BvhMotion` with
    CMU joint names, model axes, metres; raise MotionFileError naming the file and the problem.

    Every rotating joint gets ZYX Euler channels of its local rotation turned into model axes
    (R' = M·R·Mᵀ with M = `DEEPMIMIC_TO_MODEL`); offsets and the root's path are turned by M.
    The frame time is the median per-frame duration, which at least 95% of the frames must have.
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text())
        frames = np.asarray(document["Frames"], dtype=np.float64)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MotionFileError(f"{path}: cannot read the clip ({error})") from error
    except (KeyError, TypeError, ValueError) as error:
        raise MotionFileError(f"{path}: not a DeepMimic clip: no rectangular 'Frames' array of numbers "
                              f"({error})") from error
    if frames.ndim != 2 or frames.shape[1] != DEEPMIMIC_VALUES_PER_FRAME or len(frames) == 0:
        raise MotionFileError(f"{path}: expected frames of {DEEPMIMIC_VALUES_PER_FRAME} values, got an array "
                              f"of shape {frames.shape}")
    if not np.isfinite(frames).all():
        raise MotionFileError(f"{path}: frame {int(np.flatnonzero(~np.isfinite(frames).all(axis=1))[0])} holds a "
                              "value that is not a finite number")
    # The last frame's duration is 0 in the clips (nothing follows it); a rare odd one (humanoid3d_roll
    # has one of 0.033 s among 0.017 s) is played at the clip's rate; most frames must share it.
    durations = frames[:-1, 0] if len(frames) > 1 else frames[:, 0]
    frame_time = float(np.median(durations))
    if not frame_time > 0 or np.mean(np.abs(durations - frame_time) > 0.01 * frame_time) > 0.05:
        raise MotionFileError(f"{path}: the frame durations are not one positive rate "
                              f"({durations.min():g} to {durations.max():g} s)")
    names = [name for name, *_ in _DEEPMIMIC_SKELETON]
    parents = [-1 if parent is None else names.index(parent) for _, parent, _, _ in _DEEPMIMIC_SKELETON]
    offsets = np.array([offset for _, _, offset, _ in _DEEPMIMIC_SKELETON]) * _URDF_METRES @ DEEPMIMIC_TO_MODEL.T
    euler = np.zeros((len(frames), len(names), 3))
    orders = []
    for joint, (_, _, _, columns) in enumerate(_DEEPMIMIC_SKELETON):
        if not columns:
            orders.append("")
            continue
        if len(columns) == 4:  # (w, x, y, z) -> scipy's (x, y, z, w)
            quaternions = frames[:, list(columns[1:]) + [columns[0]]]
            if (np.linalg.norm(quaternions, axis=1) < 1e-6).any():
                raise MotionFileError(f"{path}: a zero quaternion for the joint '{names[joint]}'")
            local = Rotation.from_quat(quaternions)
        else:
            local = Rotation.from_rotvec(frames[:, columns[0], None] * np.array([0.0, 0.0, 1.0]))
        turned = DEEPMIMIC_TO_MODEL @ local.as_matrix() @ DEEPMIMIC_TO_MODEL.T
        with warnings.catch_warnings():  # gimbal lock only makes the split of angles arbitrary, not R
            warnings.simplefilter("ignore", UserWarning)
            euler[:, joint] = Rotation.from_matrix(turned).as_euler("ZYX", degrees=True)
        orders.append("ZYX")
    root_translation = frames[:, 1:4] @ DEEPMIMIC_TO_MODEL.T
    return BvhMotion(path, names, parents, offsets, orders, frame_time, euler, root_translation)


def read_motion(path: str | Path) -> BvhMotion:
    """A motion file by its suffix: ``.bvh`` (`read_bvh`) or a DeepMimic ``.txt`` clip (`read_deepmimic`)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".bvh":
        return read_bvh(path)
    if suffix == ".txt":
        return read_deepmimic(path)
    raise MotionFileError(f"{path}: unknown motion format '{suffix}' (expected .bvh or a DeepMimic .txt clip)")


def deepmimic_motion_dir() -> Path:
    """pybullet_data's folder of DeepMimic clips (installed with the ``pybullet`` package)."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "data" / "motions"


# ---------------------------------------------------------------------------- retargeting
@dataclass(frozen=True)
class BoneMapping:
    """One retargeted bone: the model bone ``target`` is turned to point along the source
    segment ``source_start`` → ``source_end``.

    The model's direction runs from ``target``'s head to ``target_end``'s head, or along the
    bone's own head→tail axis when ``target_end`` is None (the head, whose tail is no joint).
    The source segment must be rigid under one joint, the parent of ``source_end``: that
    joint's world rotation supplies the twist.
    """

    source_start: str
    source_end: str
    target: str
    target_end: str | None
    limb: bool  # a limb bone: counted in the direction-error checks of tests and docs


def _sided(side: str, source_side: str) -> tuple[BoneMapping, ...]:
    s, S = side, source_side
    return (
        BoneMapping(f"{S}UpLeg", f"{S}Leg", f"upperleg01.{s}", f"lowerleg01.{s}", True),
        BoneMapping(f"{S}Leg", f"{S}Foot", f"lowerleg01.{s}", f"foot.{s}", True),
        BoneMapping(f"{S}Foot", f"{S}ToeBase", f"foot.{s}", f"toe3-1.{s}", True),
        BoneMapping(f"{S}Shoulder", f"{S}Arm", f"clavicle.{s}", f"upperarm01.{s}", False),
        BoneMapping(f"{S}Arm", f"{S}ForeArm", f"upperarm01.{s}", f"lowerarm01.{s}", True),
        BoneMapping(f"{S}ForeArm", f"{S}Hand", f"lowerarm01.{s}", f"wrist.{s}", True),
        BoneMapping(f"{S}Hand", f"{S}HandIndex1", f"wrist.{s}", f"finger3-1.{s}", False),
    )


# In model chain order (parents first). Model bones between mapped ones (upperleg02, lowerleg02,
# spine04/02, shoulder01, upperarm02, lowerarm02, neck02/03) keep a zero rotation, so each
# mapped bone carries the unmapped ones below it rigidly up to the next mapped bone.
CMU_TO_MAKEHUMAN: tuple[BoneMapping, ...] = (
    BoneMapping("Hips", "Spine", "spine05", "spine03", False),
    BoneMapping("Spine", "Spine1", "spine03", "spine01", False),
    BoneMapping("Spine1", "Neck1", "spine01", "neck01", False),
    BoneMapping("Neck1", "Head", "neck01", "head", False),
    BoneMapping("Head", "Head" + END_SITE_SUFFIX, "head", None, False),
    *_sided("L", "Left"),
    *_sided("R", "Right"),
)
# Hip joints of both skeletons: the root is placed so that their midpoints coincide.
SOURCE_HIPS, TARGET_HIPS = ("LeftUpLeg", "RightUpLeg"), ("upperleg01.L", "upperleg01.R")
SOURCE_LEG = (("LeftUpLeg", "LeftLeg", "LeftFoot"), ("RightUpLeg", "RightLeg", "RightFoot"))
TARGET_LEG = (("upperleg01.L", "lowerleg01.L", "foot.L"), ("upperleg01.R", "lowerleg01.R", "foot.R"))


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def minimal_rotation(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(..., 3, 3) the smallest rotations taking unit vectors ``source`` (..., 3) to ``target`` (..., 3).

    Opposite vectors turn by 180° about an axis perpendicular to ``source`` (any one is minimal).
    """
    source, target = np.broadcast_arrays(_unit(source), _unit(target))
    axis = np.cross(source, target)
    sine, cosine = np.linalg.norm(axis, axis=-1), np.einsum("...d,...d->...", source, target)
    angle = np.arctan2(sine, cosine)
    opposite = (sine < 1e-9) & (cosine < 0)
    if opposite.any():
        helper = np.where(np.abs(source[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        axis = np.where(opposite[..., None], np.cross(source, helper), axis)
        sine = np.where(opposite, np.linalg.norm(axis, axis=-1), sine)
    # Parallel vectors (sine 0, not opposite) give a zero rotation vector.
    rotvecs = axis / np.maximum(sine, 1e-300)[..., None] * angle[..., None]
    return Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix().reshape(source.shape + (3,))


def _leg_length(points: dict[str, np.ndarray], legs) -> float:
    """Mean over both legs of hip→knee + knee→ankle."""
    return float(np.mean([sum(np.linalg.norm(points[b] - points[a]) for a, b in zip(leg[:-1], leg[1:]))
                          for leg in legs]))


@dataclass(frozen=True)
class _TargetRest:
    """What retargeting needs of the model's rest pose, computed once per body."""

    params: HumanParams  # one frame: the body's shape, rest pose
    heads: dict[str, np.ndarray]  # bone label -> (3,) rest head, model axes, metres
    axes: dict[str, np.ndarray]  # bone label -> (3,) rest head→tail unit direction


def _target_rest(model: HumanModel, body: HumanParams | None) -> _TargetRest:
    params = model.neutral_params(1)
    if body is not None:
        params = params.replace(**{name: value.detach().to(model.dtype) for name, value in body.tensors().items()
                                   if not PARAM_GROUP_BY_NAME[name].per_frame})
    with torch.no_grad():
        output = model(params, vertices=False)
    heads = output.joints[0].double().numpy()
    axes = output.joint_transforms[0, :, :3, 1].double().numpy()  # a bone frame's y axis runs head→tail
    return _TargetRest(params, dict(zip(model.bone_labels, heads)), dict(zip(model.bone_labels, axes)))


def retarget_bvh(model: HumanModel, motion: BvhMotion, body: HumanParams | None = None) -> HumanParams:
    """HumanParams over the F frames of ``motion`` that pose ``model`` like the source skeleton.

    Every mapped bone's world rotation is W = C · R_src · A: A, the minimal rotation from the
    model's rest direction to the source's rest direction; R_src, the source joint's world
    rotation (so the bone twists as the source does); C, the minimal rotation that makes the
    direction exact (the identity for a rigid source segment). Unmapped bones keep a zero
    rotation; each pose vector is the local-ref delta D = W_parentᵀ · W. The root turns with the
    source's root, and is placed so that the model's hip midpoint lands on the source's, scaled
    by model leg length / source leg length. Expression, hands, eyes and tongue stay neutral.

    Args:
        model: the target model.
        motion: a BVH with the CMU skeleton (the joints named in `CMU_TO_MAKEHUMAN`).
        body: whose shape to retarget onto (its shape groups are used); the neutral body if None.
    """
    return _retarget(model, _target_rest(model, body), motion)


def _retarget(model: HumanModel, rest: _TargetRest, motion: BvhMotion) -> HumanParams:
    labels, parents = model.bone_labels, model.bone_parents
    source_rotations, source_positions = motion.forward_kinematics()
    source_rest = dict(zip(motion.joint_names, motion.rest_positions()))

    mapped = {}  # model bone index -> (F, 3, 3) world rotation
    for mapping in CMU_TO_MAKEHUMAN:
        start, end = motion.index(mapping.source_start), motion.index(mapping.source_end)
        target_rest = (rest.axes[mapping.target] if mapping.target_end is None
                       else rest.heads[mapping.target_end] - rest.heads[mapping.target])
        align = minimal_rotation(target_rest, source_rest[mapping.source_end] - source_rest[mapping.source_start])
        twisted = source_rotations[:, motion.parents[end]] @ align
        correction = minimal_rotation(twisted @ _unit(target_rest),
                                      source_positions[:, end] - source_positions[:, start])
        mapped[labels.index(mapping.target)] = correction @ twisted
    root_rotation = source_rotations[:, motion.parents.index(-1)]
    world = [root_rotation]  # bone order lists parents first; unmapped bones inherit their parent's rotation
    for bone in range(1, len(labels)):
        world.append(mapped.get(bone, world[parents[bone]]))

    body_index = {label: i for i, label in enumerate(model.body_joint_labels)}
    body_pose = np.zeros((motion.num_frames, len(body_index), 3))
    for bone, rotation in mapped.items():
        delta = np.swapaxes(world[parents[bone]], -1, -2) @ rotation
        body_pose[:, body_index[labels[bone]]] = Rotation.from_matrix(delta).as_rotvec()

    scale = _leg_length(rest.heads, TARGET_LEG) / _leg_length(source_rest, SOURCE_LEG)
    source_hips = np.mean([source_positions[:, motion.index(j)] for j in SOURCE_HIPS], axis=0)  # (F, 3)
    target_hips = np.mean([rest.heads[j] for j in TARGET_HIPS], axis=0)  # (3,), relative to the root
    transl = scale * source_hips - root_rotation @ target_hips

    def tensor(array):
        return torch.as_tensor(array, dtype=model.dtype)

    return rest.params.frames([0] * motion.num_frames).replace(
        global_orient=tensor(Rotation.from_matrix(root_rotation).as_rotvec()),
        transl=tensor(transl), body_pose=tensor(body_pose))


# --------------------------------------------------------------------------- pose library
def trial_id(path: str | Path) -> str:
    """The CMU trial a file comes from: its name's ``SS_TT`` prefix (``01_02_b.bvh`` -> ``01_02``)."""
    stem = Path(path).stem
    match = re.match(r"\d+_\d+", stem)
    return match.group(0) if match else stem


def load_pose_library(model: HumanModel, directory: str | Path, mirror: bool = True,
                      body: HumanParams | None = None) -> tuple[HumanParams, list[str]]:
    """Every ``*.bvh`` of ``directory`` retargeted, frames concatenated in file-name order.

    Returns:
        params over N frames (2x the source frames with ``mirror``: the mirrored copies,
        ``model.mirror``, follow the originals), and the (N,) trial id of each frame (a mirrored
        frame keeps its source's trial, so a trial split keeps both copies on one side).
    """
    paths = sorted(Path(directory).glob("*.bvh"))
    if not paths:
        raise MotionFileError(f"{directory}: no .bvh files")
    rest = _target_rest(model, body)
    parts, trial_ids = [], []
    for path in paths:
        params = _retarget(model, rest, read_bvh(path))
        parts.append(params)
        trial_ids += [trial_id(path)] * params.num_frames
    if mirror:
        parts += [model.mirror(params) for params in parts]
        trial_ids += trial_ids
    library = {name: torch.cat([getattr(p, name) for p in parts]) if PARAM_GROUP_BY_NAME[name].per_frame
               else value for name, value in parts[0].tensors().items()}
    return HumanParams(**library), trial_ids


def split_by_trial(trial_ids: list[str], held_out_fraction: float,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (train, held_out): a random ``held_out_fraction`` of the trials, whole, is held out.

    At least one trial is held out when the fraction is positive and there are two trials or more.
    """
    if not 0.0 <= held_out_fraction < 1.0:
        raise ValueError(f"held_out_fraction must be in [0, 1), got {held_out_fraction}")
    trials = sorted(set(trial_ids))
    count = round(held_out_fraction * len(trials))
    if held_out_fraction > 0 and len(trials) > 1:
        count = min(max(count, 1), len(trials) - 1)
    held_out_trials = set(np.random.default_rng(seed).permutation(trials)[:count].tolist())
    held_out = np.array([trial in held_out_trials for trial in trial_ids], dtype=bool)
    return np.flatnonzero(~held_out), np.flatnonzero(held_out)
