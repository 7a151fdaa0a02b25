"""`HumanParams`: the parameters of one person over a sequence, and their file format.

Shape parameters (β, γ, ζ) are shared by every frame of a sequence; expression, tongue and
pose are per frame. Rotations are axis-angle vectors (radians) expressed in the model's rest
axes (x: the subject's left, y: up, z: forward), see docs/CONVENTIONS.md.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from holocap.npzfile import read_npz, write_npz_atomic

FILE_FORMAT = "holocap.human_params"
FILE_VERSION = 1


@dataclass(frozen=True)
class ParamGroup:
    """How one parameter group is laid out and what values it may take."""

    name: str
    symbol: str
    per_frame: bool
    rotation: bool  # trailing axis of 3 holds axis-angle vectors
    low: float | None
    high: float | None
    meaning: str


# The order here is the order of fields in HumanParams and of groups in docs/MODEL.md.
PARAM_GROUPS: tuple[ParamGroup, ...] = (
    ParamGroup("body_shape", "β", False, False, None, None,
               "Anny phenotypes (gender, age, muscle, weight, height, proportions; each in [0, 1]) "
               "followed by the body's local changes (each in [-1, 1])"),
    ParamGroup("face_shape", "γ", False, False, -1.0, 1.0,
               "local changes of the face: nose, mouth, eyes, eyebrows, ears, chin, cheeks, forehead, head"),
    ParamGroup("hand_shape", "ζ", False, False, -1.0, 1.0,
               "local changes of the hands (finger length, diameter, spacing, hand scale, ...)"),
    ParamGroup("expression", "ψ", True, False, 0.0, 1.0,
               "the 52 ARKit facial actions (tongueOut included), 0 = neutral, 1 = full"),
    ParamGroup("tongue", "θ_tongue", True, True, None, None,
               "tongue articulation: rotation of each of the 11 MakeHuman tongue bones"),
    ParamGroup("global_orient", "θ_0", True, True, None, None,
               "rotation of the whole body about the root joint, world axes"),
    ParamGroup("transl", "t", True, False, None, None,
               "world position of the root joint, metres"),
    ParamGroup("body_pose", "θ_body", True, True, None, None,
               "rotation of each body joint relative to its parent (spine, neck, head, limbs, toes)"),
    ParamGroup("left_hand_pose", "θ_lhand", True, True, None, None,
               "15 finger joints and 4 metacarpals of the left hand"),
    ParamGroup("right_hand_pose", "θ_rhand", True, True, None, None,
               "15 finger joints and 4 metacarpals of the right hand"),
    ParamGroup("eye_pose", "θ_eyes", True, True, None, None,
               "gaze: rotation of the left and right eyeball"),
)
PARAM_GROUP_BY_NAME = {group.name: group for group in PARAM_GROUPS}


class ParamsFileError(ValueError):
    """A HumanParams file that cannot be read; the message names the file and the field."""


@dataclass
class HumanParams:
    """Parameters of one person over F frames.

    Shapes (S* are model dimensions, see ``HumanModel.param_shapes``):
        body_shape (Sβ,), face_shape (Sγ,), hand_shape (Sζ,),
        expression (F, 52), tongue (F, 11, 3), global_orient (F, 3), transl (F, 3),
        body_pose (F, Jb, 3), left_hand_pose (F, 19, 3), right_hand_pose (F, 19, 3),
        eye_pose (F, 2, 3).
    """

    body_shape: torch.Tensor
    face_shape: torch.Tensor
    hand_shape: torch.Tensor
    expression: torch.Tensor
    tongue: torch.Tensor
    global_orient: torch.Tensor
    transl: torch.Tensor
    body_pose: torch.Tensor
    left_hand_pose: torch.Tensor
    right_hand_pose: torch.Tensor
    eye_pose: torch.Tensor

    @property
    def num_frames(self) -> int:
        return int(self.transl.shape[0])

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes: torch.Tensor) -> "HumanParams":
        return dataclasses.replace(self, **changes)

    def map(self, fn) -> "HumanParams":
        """A copy with ``fn`` applied to every tensor (e.g. ``lambda t: t.detach()``)."""
        return HumanParams(**{name: fn(value) for name, value in self.tensors().items()})

    def frames(self, index) -> "HumanParams":
        """The frames selected by ``index`` (a slice, list or tensor); shape is kept."""
        return HumanParams(**{
            name: value if not PARAM_GROUP_BY_NAME[name].per_frame else value[index]
            for name, value in self.tensors().items()
        })

    def save(self, path: str | os.PathLike, labels: dict[str, list[str]] | None = None) -> None:
        """Write the versioned ``.npz`` file (docs/FORMAT.md), atomically.

        ``labels`` (optional) stores the names along each labelled axis, e.g.
        ``HumanModel.param_labels``, so the file explains itself.
        """
        arrays = {name: value.detach().cpu().numpy() for name, value in self.tensors().items()}
        arrays["format"] = np.array(FILE_FORMAT)
        arrays["version"] = np.array(FILE_VERSION)
        for name, names in (labels or {}).items():
            arrays[f"labels/{name}"] = np.array(names)
        write_npz_atomic(Path(path), arrays)

    @classmethod
    def load(cls, path: str | os.PathLike, dtype: torch.dtype = torch.float32) -> "HumanParams":
        arrays = read_npz(Path(path), FILE_FORMAT, FILE_VERSION, ParamsFileError)
        values = {}
        for group in PARAM_GROUPS:
            if group.name not in arrays:
                raise ParamsFileError(f"{path}: missing field '{group.name}'")
            value = arrays[group.name]
            if not np.issubdtype(value.dtype, np.floating):
                raise ParamsFileError(f"{path}: field '{group.name}' must hold floats, got {value.dtype}")
            values[group.name] = torch.as_tensor(value, dtype=dtype)
        params = cls(**values)
        frame_counts = {name: v.shape[0] for name, v in values.items() if PARAM_GROUP_BY_NAME[name].per_frame}
        if len(set(frame_counts.values())) > 1:
            raise ParamsFileError(f"{path}: per-frame fields disagree on the frame count: {frame_counts}")
        return params
