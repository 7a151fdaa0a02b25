"""Pose representations for the flow priors: q = [local 6D rotations, normalised global joint
positions, normalised global 6D rotations], as in the paper's neural pose prior.

A `Skeleton` is a small kinematic tree (bone names, parents, rest heads, a few end points) cut
out of the neutral `HumanModel`, stored with the prior weights so that evaluating the prior
needs no model. Forward kinematics is the model's own ``local-ref`` chain: every rotation
acts in world-aligned rest axes, ``G_c = G_p D_c`` and ``w_c = w_p + G_p (h_c - h_p)``.

Body: the 63 ``body_pose`` joints are chained under the root; the root orientation has its
heading (the twist about the vertical y axis) removed and the root sits at the origin, so the
pose faces forward (+z) while keeping its tilt (lying down stays lying down). The flow sees
only the **modelled joints** (those CMU drives); a modelled joint's local rotation is the
product of the rotations of its segment, i.e. a split twist bone (``upperarm02``, ...) is folded
into the joint that carries it, so whatever a fitter does with the split bones the flow sees
the resulting segment rotation.

Hands: the 19 hand joints under the wrist, in the wrist's frame (wrist at the origin, identity
orientation). Right hands are mirrored onto the left (rotation vectors times [1, -1, -1]) so one
prior serves both.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import roma
import torch

# Modelled body joints: name -> the chain of body bones whose rotations it folds together
# (parent first). Everything CMU drives; see docs/PRIORS.md.
BODY_SEGMENTS: dict[str, tuple[str, ...]] = {
    "spine05": ("spine05",),
    "spine03": ("spine04", "spine03"),
    "spine01": ("spine02", "spine01"),
    "neck01": ("neck01", "neck02", "neck03"),
    "head": ("head",),
    **{f"{name}.{side}": chain for side in "LR" for name, chain in (
        ("upperleg01", (f"upperleg01.{side}", f"upperleg02.{side}")),
        ("lowerleg01", (f"lowerleg01.{side}", f"lowerleg02.{side}")),
        ("foot", (f"foot.{side}",)),
        ("clavicle", (f"clavicle.{side}", f"shoulder01.{side}")),
        ("upperarm01", (f"upperarm01.{side}", f"upperarm02.{side}")),
        ("lowerarm01", (f"lowerarm01.{side}", f"lowerarm02.{side}")),
        ("wrist", (f"wrist.{side}",)),
    )},
}
# Points whose normalised positions enter q besides the modelled joints' heads.
BODY_EXTRA_POINTS = ("toe3-1.L", "toe3-1.R", "head:tail", "wrist.L:tail", "wrist.R:tail")
HAND_FINGERTIPS = tuple(f"finger{k}-3.L:tail" for k in range(1, 6))
MIRROR_ROTVEC = (1.0, -1.0, -1.0)


def _safe_normalise(vector: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return vector / torch.sqrt((vector * vector).sum(-1, keepdim=True) + eps)


def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) to rotation matrices (..., 3, 3), with finite gradients everywhere."""
    return roma.rotvec_to_rotmat(rotvec)


def sixd(rotmat: torch.Tensor) -> torch.Tensor:
    """The 6D representation (first two columns) of rotation matrices (..., 3, 3) -> (..., 6)."""
    return rotmat[..., :, :2].transpose(-1, -2).reshape(*rotmat.shape[:-2], 6)


def remove_heading(rotmat: torch.Tensor) -> torch.Tensor:
    """R with its twist about the vertical (y) axis removed: the pose faces +z.

    Swing-twist on the quaternion (x, y, z, w): twist = normalise(0, y, 0, w); a smooth
    normalisation keeps gradients finite at the singular configuration (w = y = 0).
    """
    quat = roma.rotmat_to_unitquat(rotmat)  # (..., 4) xyzw
    twist = torch.stack([torch.zeros_like(quat[..., 0]), quat[..., 1], torch.zeros_like(quat[..., 0]),
                         quat[..., 3]], dim=-1)
    twist = _safe_normalise(twist)
    inverse = twist * twist.new_tensor([-1.0, -1.0, -1.0, 1.0])
    return roma.unitquat_to_rotmat(inverse) @ rotmat


@dataclass
class Skeleton:
    """A kinematic tree cut out of the neutral model (positions in metres, model axes).

    Attributes:
        bones: bone names; index 0 is the tree's root (``root`` or the wrist).
        parents: parent index of each bone (-1 for the root), parents before children.
        heads: (B, 3) rest heads, relative to the root's head.
        points: names of the extra points (``"bone:tail"`` for a bone's tail, else a bone's head).
        point_bones: (P,) bone each extra point moves with; point_offsets: (P, 3) rest offset from
            that bone's head.
        modelled: names of the modelled joints; segments: per modelled joint, the bone indices
            folded into its local rotation.
    """

    bones: list[str]
    parents: list[int]
    heads: torch.Tensor
    points: list[str]
    point_bones: list[int]
    point_offsets: torch.Tensor
    modelled: list[str]
    segments: list[list[int]]

    # ------------------------------------------------------------ persistence
    def state(self) -> dict:
        return {"bones": list(self.bones), "parents": list(self.parents), "heads": self.heads.clone(),
                "points": list(self.points), "point_bones": list(self.point_bones),
                "point_offsets": self.point_offsets.clone(), "modelled": list(self.modelled),
                "segments": [list(s) for s in self.segments]}

    @classmethod
    def from_state(cls, state: dict) -> "Skeleton":
        return cls(bones=list(state["bones"]), parents=[int(p) for p in state["parents"]],
                   heads=state["heads"].float(), points=list(state["points"]),
                   point_bones=[int(b) for b in state["point_bones"]], point_offsets=state["point_offsets"].float(),
                   modelled=list(state["modelled"]), segments=[[int(i) for i in s] for s in state["segments"]])

    @property
    def feature_dim(self) -> int:
        joints = len(self.modelled)
        return 6 * joints + 3 * (joints + len(self.points)) + 6 * joints

    # ------------------------------------------------------------ kinematics
    @cached_property
    def _levels(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The bones by depth in the tree, the root alone first: per level, its bones' indices and
        each one's parent's position in the level before (so forward kinematics runs one batched
        product per level instead of one per bone: 13 levels against the body's 64 bones)."""
        depth = [0] * len(self.bones)
        for bone in range(1, len(self.bones)):
            depth[bone] = depth[self.parents[bone]] + 1
        levels = [[b for b in range(len(self.bones)) if depth[b] == d] for d in range(max(depth) + 1)]
        return [(torch.tensor(level), torch.tensor([levels[d - 1].index(self.parents[b]) for b in level] if d else []))
                for d, level in enumerate(levels)]

    @cached_property
    def _segment_chains(self) -> torch.Tensor:
        """(M, S) bone indices of each segment, parent first, padded with B (the identity appended
        after the B bones' rotations) to the longest segment's length S."""
        longest = max(len(segment) for segment in self.segments)
        return torch.tensor([list(segment) + [len(self.bones)] * (longest - len(segment)) for segment in self.segments])

    def features(self, root_rotation: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
        """q for (N, 3, 3) root rotations and (N, B-1, 3, 3) local rotations of bones[1:]."""
        count = rotations.shape[0]
        local = torch.cat([root_rotation[:, None], rotations], dim=1)  # (N, B, 3, 3)
        heads = self.heads.to(rotations)
        parents = torch.tensor(self.parents[1:])
        offsets = torch.cat([heads[:1], heads[1:] - heads[parents]])  # (B, 3): each head from its parent's
        level_rotations, level_positions = [local[:, :1]], [heads[:1].expand(count, 1, 3)]
        for level, parent in self._levels[1:]:
            parent_rotation = level_rotations[-1][:, parent]
            level_rotations.append(parent_rotation @ local[:, level])
            level_positions.append(level_positions[-1][:, parent] + (parent_rotation @ offsets[level, :, None])[..., 0])
        inverse = torch.argsort(torch.cat([level for level, _ in self._levels]))
        world_rot_t = torch.cat(level_rotations, dim=1)[:, inverse]  # (N, B, 3, 3)
        world_pos_t = torch.cat(level_positions, dim=1)[:, inverse]  # (N, B, 3)
        chains = self._segment_chains
        padded = torch.cat([local, torch.eye(3, dtype=local.dtype).expand(count, 1, 3, 3)], dim=1)
        seg_local_t = padded[:, chains[:, 0]]  # (N, M, 3, 3)
        for step in range(1, chains.shape[1]):
            seg_local_t = seg_local_t @ padded[:, chains[:, step]]
        heads_idx = [segment[0] for segment in self.segments]
        last_idx = [segment[-1] for segment in self.segments]
        points = world_pos_t[:, self.point_bones] + torch.einsum(
            "npab,pb->npa", world_rot_t[:, self.point_bones], self.point_offsets.to(rotations))
        positions = torch.cat([world_pos_t[:, heads_idx], points], dim=1)
        return torch.cat([sixd(seg_local_t).flatten(1), positions.flatten(1),
                          sixd(world_rot_t[:, last_idx]).flatten(1)], dim=1)


def _rest_geometry(model) -> tuple[torch.Tensor, torch.Tensor]:
    """Neutral rest heads and tails (J, 3) of every bone, model axes, root at the origin."""
    from holocap.model.human_model import ANNY_TO_MODEL

    params = model.neutral_params(1)
    identity = model.identity_coefficients(params).to(torch.float64)
    heads = (model.template_bone_heads.double()
             + torch.einsum("k,kjd->jd", identity[0], model.identity_bone_heads_blendshapes.double()))
    tails = (model.template_bone_tails.double()
             + torch.einsum("k,kjd->jd", identity[0], model.identity_bone_tails_blendshapes.double()))
    root = heads[0]
    return (heads - root) @ ANNY_TO_MODEL.T, (tails - root) @ ANNY_TO_MODEL.T


def _cut(model, bones: list[str], points: tuple[str, ...], segments: dict[str, tuple[str, ...]]) -> Skeleton:
    heads, tails = _rest_geometry(model)
    index = {b: i for i, b in enumerate(model.bone_labels)}
    local = {b: i for i, b in enumerate(bones)}
    parents = [-1] + [local[model.bone_labels[model.bone_parents[index[b]]]] for b in bones[1:]]
    origin = heads[index[bones[0]]]
    point_bones, point_offsets = [], []
    for point in points:
        bone, _, which = point.partition(":")
        position = tails[index[bone]] if which == "tail" else heads[index[bone]]
        # A point that is a head of a bone outside the tree moves with its parent in the tree.
        carrier = bone if bone in local else model.bone_labels[model.bone_parents[index[bone]]]
        point_bones.append(local[carrier])
        point_offsets.append(position - heads[index[carrier]])
    return Skeleton(bones=bones, parents=parents, heads=(heads[[index[b] for b in bones]] - origin).float(),
                    points=list(points), point_bones=point_bones,
                    point_offsets=torch.stack(point_offsets).float(), modelled=list(segments),
                    segments=[[local[b] for b in chain] for chain in segments.values()])


def body_skeleton(model) -> Skeleton:
    """The root and the 63 body joints, with the modelled joints of ``BODY_SEGMENTS``."""
    return _cut(model, [model.bone_labels[0]] + list(model.body_joint_labels), BODY_EXTRA_POINTS, BODY_SEGMENTS)


def hand_skeleton(model) -> Skeleton:
    """The left wrist and its 19 hand joints (every one modelled, each on its own)."""
    bones = ["wrist.L"] + list(model.left_hand_joint_labels)
    return _cut(model, bones, HAND_FINGERTIPS, {b: (b,) for b in model.left_hand_joint_labels})


def body_features(skeleton: Skeleton, global_orient: torch.Tensor, body_pose: torch.Tensor) -> torch.Tensor:
    """q_b (N, D) for global_orient (N, 3) and body_pose (N, 63, 3), heading removed."""
    root = remove_heading(rotvec_to_rotmat(global_orient))
    return skeleton.features(root, rotvec_to_rotmat(body_pose))


def hand_features(skeleton: Skeleton, hand_pose: torch.Tensor, right: bool = False) -> torch.Tensor:
    """q_h (N, D) for a hand pose (N, 19, 3); a right hand is mirrored onto the left first."""
    if right:
        hand_pose = hand_pose * hand_pose.new_tensor(MIRROR_ROTVEC)
    eye = torch.eye(3, dtype=hand_pose.dtype, device=hand_pose.device).expand(hand_pose.shape[0], 3, 3)
    return skeleton.features(eye, rotvec_to_rotmat(hand_pose))
