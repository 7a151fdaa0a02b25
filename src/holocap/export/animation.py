"""The capture as a skinned, morphing mesh: what glTF (and any LBS engine) plays back exactly.

holocap's model is ``v_f = place_f(Σ_j w_j T_j,f (rest + identity + expression_f))``. Played back
by a standard skinning engine it becomes

* a bind mesh: the identity shape (body, face, hand shape baked in) at zero pose, zero
  expression, the root at the origin, model axes (y up);
* 52 morph targets: the ARKit expression blendshapes rotated into model axes; weights per frame;
* inverse bind matrices: the inverses of the bind pose's bone frames ``B_j``;
* per frame, each bone's world matrix ``M_j,f = P_j,f · R_j,f⁻¹ · B_j``, where ``P`` are the posed
  bone frames (``ModelOutput.joint_transforms``) and ``R`` the rest bone frames with the same
  frame's expression. Expressions move a few rest bones (neck, tongue); for every other bone
  ``R = B`` and ``M = P``, the model's own bone frame. Skin matrix ``M B⁻¹ = P R⁻¹`` is then
  exactly holocap's skinning transform, so playback reproduces holocap's vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from holocap.model import HumanModel, HumanParams


@dataclass
class SkinnedAnimation:
    """Everything a skinned-mesh file needs, float64 unless noted, model axes (y up), metres.

    bind_vertices (V, 3), faces (T, 3) int, morph_targets (E, V, 3) displacements,
    morph_weights (F, E), joint_weights (V, K) float, joint_indices (V, K) int,
    bone_labels (J,), bone_parents (J,) (-1: root), bind_matrices (J, 4, 4) bone → model at bind,
    world_matrices (F, J, 4, 4), local_translations (F, J, 3), local_rotations (F, J, 4) as
    quaternions x y z w (sign-continuous over time), times (F,) seconds from 0,
    expression_labels (E,).
    """

    bind_vertices: np.ndarray
    faces: np.ndarray
    morph_targets: np.ndarray
    morph_weights: np.ndarray
    joint_weights: np.ndarray
    joint_indices: np.ndarray
    bone_labels: list[str]
    bone_parents: list[int]
    bind_matrices: np.ndarray
    world_matrices: np.ndarray
    local_translations: np.ndarray
    local_rotations: np.ndarray
    times: np.ndarray
    expression_labels: list[str]
    bind_tails: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.world_matrices.shape[0])

    def posed_vertices(self, frame: int) -> np.ndarray:
        """(V, 3) vertices of one frame by plain LBS + morphs, as a player computes them."""
        rest = self.bind_vertices + np.einsum("e,evd->vd", self.morph_weights[frame], self.morph_targets)
        skin = self.world_matrices[frame] @ np.linalg.inv(self.bind_matrices)  # (J, 4, 4)
        per_influence = skin[self.joint_indices]  # (V, K, 4, 4)
        blended = np.einsum("vk,vkab->vab", self.joint_weights, per_influence)
        return np.einsum("vab,vb->va", blended[..., :3, :3], rest) + blended[..., :3, 3]


def frame_times(timestamps: np.ndarray | None, num_frames: int, fps: float = 30.0) -> np.ndarray:
    """Seconds from 0: the capture's timestamps when they increase strictly, else ``frame / fps``."""
    if timestamps is not None and len(timestamps) == num_frames:
        times = np.asarray(timestamps, dtype=np.float64)
        if np.all(np.isfinite(times)) and (num_frames == 1 or np.all(np.diff(times) > 0)):
            return times - times[0]
    return np.arange(num_frames) / fps


def _rest_params(model: HumanModel, params: HumanParams, expression: torch.Tensor) -> HumanParams:
    frames = expression.shape[0]
    rest = model.neutral_params(frames)
    return rest.replace(body_shape=params.body_shape.to(model.dtype), face_shape=params.face_shape.to(model.dtype),
                        hand_shape=params.hand_shape.to(model.dtype), expression=expression.to(model.dtype))


def skinned_animation(model: HumanModel, params: HumanParams, timestamps: np.ndarray | None = None) -> SkinnedAnimation:
    """The capture's parameters as bind mesh, morph targets, skin and per-frame bone transforms."""
    params = params.map(lambda value: value.detach().to(model.dtype))
    frames = params.num_frames
    with torch.no_grad():
        posed = model(params, vertices=False).joint_transforms.double().numpy()  # P (F, J, 4, 4)
        rest_now = model(_rest_params(model, params, params.expression), vertices=False, validate=False)
        bind_output = model(_rest_params(model, params, torch.zeros_like(params.expression[:1])), validate=False)
    rest_now = rest_now.joint_transforms.double().numpy()  # R (F, J, 4, 4)
    bind = bind_output.joint_transforms[0].double().numpy()  # B (J, 4, 4)
    world = posed @ np.linalg.inv(rest_now) @ bind[None]
    parents = list(model.bone_parents)
    local = world.copy()
    for joint, parent in enumerate(parents):
        if parent >= 0:
            local[:, joint] = np.linalg.inv(world[:, parent]) @ world[:, joint]
    quaternions = Rotation.from_matrix(local[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(frames, -1, 4)
    for frame in range(1, frames):  # the shorter way round between keys, for linear/slerp playback
        flip = np.sum(quaternions[frame] * quaternions[frame - 1], axis=-1) < 0
        quaternions[frame, flip] *= -1.0
    anny_to_model = model.anny_to_model.double().numpy()
    morph_targets = model.expression_blendshapes.double().numpy() @ anny_to_model.T
    with torch.no_grad():
        identity = model.identity_coefficients(params)[0]
        tails = model.template_bone_tails + torch.einsum("k,kjd->jd", identity, model.identity_bone_tails_blendshapes)
        root_head = model.template_bone_heads[0] + torch.einsum("k,kd->d", identity,
                                                                model.identity_bone_heads_blendshapes[:, 0])
    bind_tails = (tails - root_head).double().numpy() @ anny_to_model.T
    weights = model.vertex_bone_weights.double().numpy()
    weights = weights / weights.sum(axis=1, keepdims=True)
    return SkinnedAnimation(
        bind_vertices=bind_output.vertices[0].double().numpy(), faces=np.asarray(model.faces, dtype=np.int64),
        morph_targets=morph_targets, morph_weights=params.expression.double().numpy(),
        joint_weights=weights, joint_indices=model.vertex_bone_indices.long().numpy(),
        bone_labels=list(model.bone_labels), bone_parents=parents, bind_matrices=bind, world_matrices=world,
        local_translations=local[..., :3, 3], local_rotations=quaternions,
        times=frame_times(timestamps, frames), expression_labels=list(model.expression_labels),
        bind_tails=bind_tails)
