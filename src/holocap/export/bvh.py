"""BVH export: the capture's skeleton motion (115 bones), readable by Blender, MotionBuilder, ...

Axes and units are holocap's: y up, the subject facing +z at rest, **metres** (BVH has no unit
field; Blender's importer reads metres at scale 1). Every joint's rest axes are world-aligned
(zero rotation = the bind pose of the glTF export: the captured identity, arms out as the model's
rest pose), offsets are the bind pose's bone heads, leaves end at their bone tails. The root
``root`` has 6 channels (position, then ``Zrotation Xrotation Yrotation``), every other joint 3.
A joint's channels hold its rotation relative to its parent, from the bind pose.

Not carried (BVH has no place for them): the mesh, the 52 expressions, and the few millimetres
by which expressions move the rest heads of the neck and tongue bones (glTF carries all three).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from holocap.atomic import write_text_atomic
from .animation import SkinnedAnimation

EULER_ORDER = "ZXY"  # upper case: intrinsic, R = Rz · Rx · Ry, as BVH composes its channels
CHANNEL_NAMES = {"X": "Xrotation", "Y": "Yrotation", "Z": "Zrotation"}


def bvh_motion(animation: SkinnedAnimation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bind offsets (J, 3), root positions (F, 3) and per-joint Euler angles (F, J, 3) in degrees."""
    bind_rotation = animation.bind_matrices[:, :3, :3]
    world_rotation = animation.world_matrices[..., :3, :3] @ bind_rotation.transpose(0, 2, 1)[None]  # bind → posed
    heads = animation.bind_matrices[:, :3, 3]
    offsets = heads.copy()
    local = world_rotation.copy()
    for joint, parent in enumerate(animation.bone_parents):
        if parent >= 0:
            offsets[joint] = heads[joint] - heads[parent]
            local[:, joint] = world_rotation[:, parent].transpose(0, 2, 1) @ world_rotation[:, joint]
    frames, joints = local.shape[:2]
    euler = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler(EULER_ORDER, degrees=True).reshape(frames, joints, 3)
    root = animation.world_matrices[:, 0, :3, 3]  # the root position channels replace its offset
    return offsets, root, euler


def bvh_text(animation: SkinnedAnimation, decimals: int = 6) -> str:
    offsets, root, euler = bvh_motion(animation)
    labels, parents = animation.bone_labels, animation.bone_parents
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(len(labels))}
    rotation_channels = " ".join(CHANNEL_NAMES[axis] for axis in EULER_ORDER)
    lines: list[str] = ["HIERARCHY"]

    def number(value: float) -> str:
        return f"{round(float(value), decimals) + 0.0:.{decimals}f}"  # + 0.0: no "-0.000000"

    def write(joint: int, depth: int) -> None:
        pad = "  " * depth
        keyword = "ROOT" if parents[joint] < 0 else "JOINT"
        lines.append(f"{pad}{keyword} {labels[joint]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {' '.join(number(v) for v in offsets[joint])}")
        if parents[joint] < 0:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rotation_channels}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {rotation_channels}")
        for child in children[joint]:
            write(child, depth + 1)
        if not children[joint]:
            tail = (animation.bind_tails[joint] - animation.bind_matrices[joint, :3, 3]
                    if animation.bind_tails is not None else np.array([0.0, 0.01, 0.0]))
            lines.append(f"{pad}  End Site")
            lines.append(pad + "  {")
            lines.append(f"{pad}    OFFSET {' '.join(number(v) for v in tail)}")
            lines.append(pad + "  }")
        lines.append(pad + "}")

    order: list[int] = []

    def visit(joint: int) -> None:  # the file order of channels: depth first, as written
        order.append(joint)
        for child in children[joint]:
            visit(child)

    for joint, parent in enumerate(parents):
        if parent < 0:
            write(joint, 0)
            visit(joint)
    times = animation.times
    frame_time = float(np.median(np.diff(times))) if len(times) > 1 else 1.0 / 30.0
    lines += ["MOTION", f"Frames: {animation.num_frames}", f"Frame Time: {frame_time:.6f}"]
    for frame in range(animation.num_frames):
        values: list[str] = []
        for joint in order:
            if parents[joint] < 0:
                values += [number(v) for v in root[frame]]
            values += [number(v) for v in euler[frame, joint]]
        lines.append(" ".join(values))
    return "\n".join(lines) + "\n"


def write_bvh(animation: SkinnedAnimation, path: str | os.PathLike) -> Path:
    """Write ``path`` (.bvh) atomically; returns the path."""
    return write_text_atomic(path, bvh_text(animation))
