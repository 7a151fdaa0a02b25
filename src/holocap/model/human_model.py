"""`HumanModel`: holocap's whole-human parametric model over Anny.

The paper's SOMA is ``M(β, γ, ζ, ψ, θ) = LBS(T(β, γ, ζ, ψ), θ, J(β, γ, ζ, ψ); W)``: a template
displaced by linear shape and expression bases, skinned about shape-dependent joints. Anny
has the same structure, so the model is Anny with its parameters regrouped as in the paper:

* β body shape — Anny's 6 phenotypes (gender, age, muscle, weight, height, proportions,
  each in [0, 1], blended by Anny's piecewise-linear phenotype basis) and the body's local
  changes (MakeHuman targets, each in [-1, 1]);
* γ face shape and ζ hand shape — the local changes of the head and of the hands;
* ψ expression — Anny's 52 ARKit facial actions (``tongueOut`` included), in [0, 1]; the
  jaw is driven by ``jawOpen``/``jawLeft``/``jawRight``/``jawForward``;
* θ pose — axis-angle rotations of every bone of the MakeHuman rig kept here: 63 body
  joints (spine, neck, head, limbs, toes), 19 per hand (15 finger joints as in MANO plus 4
  metacarpals), 2 eyes (gaze) and 11 tongue bones (33 degrees of freedom of tongue
  articulation, where the paper adds 12 blendshapes); plus global orientation and the root's
  world translation.

Why this Anny configuration:
* topology ``anny``: the full 13,718-vertex MakeHuman mesh with eyeballs and tongue;
* rig ``makehuman`` with Blender bone orientation: the only preset that keeps the tongue
  bones (Anny's cached orientations do not cover them); bones that never move a vertex, the
  breast bones and the facial-expression bones are removed, since expression is carried by
  the ARKit blendshapes instead of a second, redundant face rig;
* pose parameterisation ``local-ref``: each rotation is expressed in world-aligned rest axes
  rather than in the bone's own roll-dependent frame, so a rotation vector means the same
  thing for every joint and left/right mirroring is a sign flip.

Axes: Anny works in x-left, y-back, z-up. holocap's model axes are x = subject's left,
y = up, z = forward (as SMPL), so outputs are rotated by ``ANNY_TO_MODEL``. Rotations in
``HumanParams`` are expressed in the model axes.

Three edits make the parameter groups independent and symmetric, as the paper's model has
them: eyeballs are skinned rigidly to their eye bone and the eyelids not at all (gaze moves
only the eyeballs); the expression blendshapes leave the eyeballs alone (eye movement is the
gaze's job); the expression targets are symmetrised (averaged with their mirror image;
Anny's differ from it by up to 2 mm) so that mirroring parameters mirrors the mesh.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

import numpy as np
import roma
import torch

from holocap.model.landmarks import LandmarkSet
from holocap.model.params import PARAM_GROUP_BY_NAME, PARAM_GROUPS, HumanParams
from holocap.paths import anny_cache_dir

logger = logging.getLogger(__name__)

# model = ANNY_TO_MODEL @ anny: (x, y, z)_anny = (left, back, up) -> (left, up, forward).
ANNY_TO_MODEL = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], dtype=torch.float64)

NUM_PHENOTYPES = 6
FACE_REGIONS = frozenset({"cheek", "chin", "ear", "eyebrows", "eye", "forehead", "head", "mouth", "nose"})
HAND_REGIONS = frozenset({"hand"})
# Sideways shifts and tilts of midline parts (neck-trans-out, mouth-trans-out, head-angle-out,
# ...): MakeHuman targets that are asymmetric by design (their mirror images differ by up to
# half their size) and that mimic pose rather than shape. They stay at 0.
EXCLUDED_LOCAL_CHANGES = re.compile(r"^(?![lr]-).*-trans-out$|^head-angle-out$")
EYE_BONES = ("eye.L", "eye.R")
HEAD_BONE = "head"


class ParamsError(ValueError):
    """Parameters that do not fit the model; the message names the parameter and what it expects."""


@dataclass
class ModelOutput:
    """What one forward pass returns (world coordinates, metres).

    Attributes:
        vertices: (F, V, 3) posed mesh vertices, or None when not asked for.
        joints: (F, J, 3) world positions of the bone heads (``HumanModel.bone_labels``).
        joint_transforms: (F, J, 4, 4) bone frame → world transforms.
        landmarks: set name → (F, L, 3) landmark positions.
    """

    vertices: torch.Tensor | None
    joints: torch.Tensor
    joint_transforms: torch.Tensor
    landmarks: dict[str, torch.Tensor] = field(default_factory=dict)


def _mirror_label(label: str) -> str:
    """The left/right counterpart of a bone, local change or expression label."""
    for left, right in ((".L", ".R"), ("Left", "Right")):
        if label.endswith(left):
            return label[: -len(left)] + right
        if label.endswith(right):
            return label[: -len(right)] + left
    for left, right in (("l-", "r-"),):
        if label.startswith(left):
            return right + label[len(left):]
        if label.startswith(right):
            return left + label[len(right):]
    return label


def _local_change_region(label: str) -> str:
    return re.sub(r"^[lr]-", "", label).split("-")[0]


def build_anny_model(cache_dir=None):
    """The Anny model holocap wraps (float64, as Anny builds it). Built once, then cached."""
    import warp

    warp.config.log_level = warp.LOG_WARNING  # Warp prints a banner on init; keep capture logs clean.
    import anny
    from anny.models.model_data import (
        RigConfig,
        _breast_bone_labels,
        _facial_expression_bone_labels,
        _zero_weight_bone_labels,
    )
    from anny.paths import set_anny_cache_path

    set_anny_cache_path(cache_dir or anny_cache_dir())
    rig = RigConfig(
        base_rig="makehuman",
        bone_orientation="blender",
        root_identity_orientation=True,
        bones_to_remove=frozenset(_breast_bone_labels | _facial_expression_bone_labels | _zero_weight_bone_labels),
    )
    return anny.Anny(rig=rig, topology="anny", local_changes="default", facial_actions="all",
                     pose_parameterization="local-ref", skinning_method="warp_lbs")


class HumanModel(torch.nn.Module):
    """The whole human: body, hands, face, gaze and tongue (see the module docstring).

    ``forward(params)`` is batched over the F frames of ``params`` (shape shared), and is
    differentiable in every parameter. Ask for ``landmark_sets`` with ``vertices=False`` to
    skin only the vertices those sets use.
    """

    def __init__(self, dtype: torch.dtype = torch.float32, cache_dir=None) -> None:
        super().__init__()
        anny_model = build_anny_model(cache_dir)
        self.anny = anny_model  # kept for its phenotype-coefficient logic and for comparisons
        self.bone_labels: list[str] = list(anny_model.bone_labels)
        self.bone_parents: list[int] = list(anny_model.bone_parents)
        self.faces = anny_model.faces.clone()
        self._init_parameter_layout(anny_model)
        self._init_geometry(anny_model, dtype)
        self._subset_cache: dict[tuple[str, ...], _LandmarkSubset] = {}

    # ------------------------------------------------------------------ layout
    def _init_parameter_layout(self, anny_model) -> None:
        bones = self.bone_labels
        self.left_hand_joint_labels = [b for b in bones if re.match(r"(finger|metacarpal)", b) and b.endswith(".L")]
        self.right_hand_joint_labels = [b for b in bones if re.match(r"(finger|metacarpal)", b) and b.endswith(".R")]
        self.tongue_joint_labels = [b for b in bones if b.startswith("tongue")]
        self.eye_joint_labels = list(EYE_BONES)
        grouped = set(self.left_hand_joint_labels + self.right_hand_joint_labels + self.tongue_joint_labels
                      + self.eye_joint_labels + [bones[0]])
        self.body_joint_labels = [b for b in bones if b not in grouped]

        anny_local_labels = list(anny_model.local_change_labels)
        local_labels = [l for l in anny_local_labels if not EXCLUDED_LOCAL_CHANGES.match(l)]
        regions = [_local_change_region(label) for label in local_labels]
        self.face_shape_labels = [l for l, r in zip(local_labels, regions) if r in FACE_REGIONS]
        self.hand_shape_labels = [l for l, r in zip(local_labels, regions) if r in HAND_REGIONS]
        body_local = [l for l, r in zip(local_labels, regions) if r not in FACE_REGIONS | HAND_REGIONS]
        self.phenotype_labels = list(anny_model.phenotype_labels)
        assert len(self.phenotype_labels) == NUM_PHENOTYPES
        self.body_shape_labels = self.phenotype_labels + body_local
        self.expression_labels = list(anny_model.facial_action_labels)

        # Where our local-change groups, concatenated (body, face, hand), sit in Anny's vector.
        ours = body_local + self.face_shape_labels + self.hand_shape_labels
        self._anny_local_change_count = len(anny_local_labels)
        self.register_buffer("_local_change_positions", torch.tensor([anny_local_labels.index(l) for l in ours]),
                             persistent=False)
        # Pose groups, concatenated (root, body, left hand, right hand, tongue, eyes), into bone order.
        pose_order = ([bones[0]] + self.body_joint_labels + self.left_hand_joint_labels
                      + self.right_hand_joint_labels + self.tongue_joint_labels + self.eye_joint_labels)
        self.register_buffer("_pose_order", torch.tensor([pose_order.index(b) for b in bones]), persistent=False)

        labels = anny_model.blendshape_labels
        identity_columns = [i for i, l in enumerate(labels) if not l.startswith("facial_action:")]
        expression_columns = [i for i, l in enumerate(labels) if l.startswith("facial_action:")]
        self._identity_columns = identity_columns
        self._expression_columns = expression_columns

    @property
    def param_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of every parameter group, per frame groups without their leading F."""
        return {
            "body_shape": (len(self.body_shape_labels),),
            "face_shape": (len(self.face_shape_labels),),
            "hand_shape": (len(self.hand_shape_labels),),
            "expression": (len(self.expression_labels),),
            "tongue": (len(self.tongue_joint_labels), 3),
            "global_orient": (3,),
            "transl": (3,),
            "body_pose": (len(self.body_joint_labels), 3),
            "left_hand_pose": (len(self.left_hand_joint_labels), 3),
            "right_hand_pose": (len(self.right_hand_joint_labels), 3),
            "eye_pose": (len(self.eye_joint_labels), 3),
        }

    @property
    def param_labels(self) -> dict[str, list[str]]:
        """Names along the labelled axis of each group (for files and reports)."""
        return {
            "body_shape": self.body_shape_labels, "face_shape": self.face_shape_labels,
            "hand_shape": self.hand_shape_labels, "expression": self.expression_labels,
            "tongue": self.tongue_joint_labels, "body_pose": self.body_joint_labels,
            "left_hand_pose": self.left_hand_joint_labels, "right_hand_pose": self.right_hand_joint_labels,
            "eye_pose": self.eye_joint_labels,
        }

    def param_range(self, name: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(low, high) bounds of a bounded group, per entry; None for unbounded groups."""
        shape = self.param_shapes[name]
        if name == "body_shape":
            low = torch.full(shape, -1.0, dtype=self.dtype)
            low[:NUM_PHENOTYPES] = 0.0
            return low, torch.ones(shape, dtype=self.dtype)
        group = PARAM_GROUP_BY_NAME[name]
        if group.low is None:
            return None
        return torch.full(shape, group.low, dtype=self.dtype), torch.full(shape, group.high, dtype=self.dtype)

    # ---------------------------------------------------------------- geometry
    def _init_geometry(self, anny_model, dtype: torch.dtype) -> None:
        def buffer(name, value):
            self.register_buffer(name, torch.as_tensor(value).to(dtype), persistent=False)

        blendshapes = anny_model.blendshapes
        buffer("template_vertices", anny_model.template_vertices)
        buffer("identity_blendshapes", blendshapes[self._identity_columns])
        template = anny_model.template_vertices.numpy()
        self.register_buffer("vertex_mirror_index", torch.as_tensor(self._vertex_mirror_index(template)),
                             persistent=False)
        expression_blendshapes = self._symmetrised(blendshapes[self._expression_columns], self.expression_labels)

        eyeball_vertices = self._eyeball_vertex_sets(anny_model)
        self.eyeball_vertices = eyeball_vertices  # eye bone -> (72,) vertex indices of its eyeball
        all_eyeball = np.concatenate(list(eyeball_vertices.values()))
        expression_blendshapes[:, torch.as_tensor(all_eyeball)] = 0.0
        moved = (expression_blendshapes.abs().amax(dim=(0, 2)) > 0).nonzero().flatten()
        self.register_buffer("expression_vertex_indices", moved, persistent=False)
        buffer("expression_blendshapes", expression_blendshapes)  # (E, V, 3), dense for subsets
        buffer("expression_blendshapes_moved", expression_blendshapes[:, moved])  # (E, Ve, 3)

        buffer("template_bone_heads", anny_model.template_bone_heads)
        buffer("template_bone_tails", anny_model.template_bone_tails)
        buffer("identity_bone_heads_blendshapes", anny_model.bone_heads_blendshapes[self._identity_columns])
        buffer("identity_bone_tails_blendshapes", anny_model.bone_tails_blendshapes[self._identity_columns])
        # Expressions move a few bones (neck02/03 and the tongue): keep only those, (E, Jm, 3).
        expression_heads = anny_model.bone_heads_blendshapes[self._expression_columns]
        expression_tails = anny_model.bone_tails_blendshapes[self._expression_columns]
        moved_bones = ((expression_heads.abs() + expression_tails.abs()).amax(dim=(0, 2)) > 0).nonzero().flatten()
        self.register_buffer("expression_moved_bones", moved_bones, persistent=False)
        buffer("expression_bone_heads_blendshapes", expression_heads[:, moved_bones])
        buffer("expression_bone_tails_blendshapes", expression_tails[:, moved_bones])
        buffer("bone_rolls_rotmat", anny_model.bone_rolls_rotmat)
        buffer("y_axis", anny_model.y_axis)
        buffer("degenerate_rotation", anny_model.degenerate_rotation)
        buffer("anny_to_model", ANNY_TO_MODEL)

        weights, indices = self._gaze_only_skinning(anny_model, eyeball_vertices)
        buffer("vertex_bone_weights", weights)
        self.register_buffer("vertex_bone_indices", indices, persistent=False)
        self.kinematic_chain_levels = anny_model.kinematic_chain_levels
        self.register_buffer("kinematic_chain_indices", anny_model.kinematic_chain_indices.clone(), persistent=False)

        self._shape_mirror_sign = self._local_change_mirror_signs(anny_model)

    def _eyeball_vertex_sets(self, anny_model) -> dict[str, np.ndarray]:
        """Vertices of each eyeball: the mesh components skinned to an eye bone."""
        import scipy.sparse
        import scipy.sparse.csgraph

        faces = anny_model.faces.numpy()
        count = anny_model.template_vertices.shape[0]
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        adjacency = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
        _, component = scipy.sparse.csgraph.connected_components(adjacency, directed=False)
        weights = anny_model.vertex_bone_weights.numpy()
        indices = anny_model.vertex_bone_indices.numpy()
        sets = {}
        for eye in EYE_BONES:
            bone = self.bone_labels.index(eye)
            on_bone = ((indices == bone) & (weights > 0)).any(axis=1)
            # The eyeball is the small closed component whose vertices all follow this eye bone.
            candidates = [c for c in np.unique(component[on_bone])
                          if on_bone[component == c].all()]
            if len(candidates) != 1:
                raise RuntimeError(f"cannot identify the eyeball mesh of bone {eye} in Anny's topology")
            sets[eye] = np.flatnonzero(component == candidates[0])
        return sets

    def _gaze_only_skinning(self, anny_model, eyeball_vertices) -> tuple[torch.Tensor, torch.Tensor]:
        """Skinning weights where each eyeball follows only its eye bone and no skin follows an eye."""
        count = anny_model.template_vertices.shape[0]
        dense = torch.zeros(count, len(self.bone_labels), dtype=torch.float64)
        dense.scatter_add_(1, anny_model.vertex_bone_indices.long(), anny_model.vertex_bone_weights)
        head = self.bone_labels.index(HEAD_BONE)
        eye_columns = [self.bone_labels.index(eye) for eye in EYE_BONES]
        dense[:, head] += dense[:, eye_columns].sum(dim=1)
        dense[:, eye_columns] = 0.0
        for eye, vertices in eyeball_vertices.items():
            rows = torch.as_tensor(vertices)
            dense[rows] = 0.0
            dense[rows, self.bone_labels.index(eye)] = 1.0
        width = anny_model.vertex_bone_indices.shape[1]
        weights, indices = torch.topk(dense, width, dim=1)
        weights = weights / weights.sum(dim=1, keepdim=True)
        return weights, indices.to(anny_model.vertex_bone_indices.dtype)

    def _symmetrised(self, targets: torch.Tensor, labels: list[str]) -> torch.Tensor:
        """Targets averaged with their partner's mirror image, so that mirroring is exact.

        Anny's sculpted ARKit targets are symmetric only to ~2 mm (mouthFunnel, mouthSmile*).
        """
        flip = torch.tensor([-1.0, 1.0, 1.0], dtype=targets.dtype)
        partners = [labels.index(_mirror_label(label)) for label in labels]
        return 0.5 * (targets + targets[partners][:, self.vertex_mirror_index] * flip)

    def _local_change_mirror_signs(self, anny_model) -> dict[str, float]:
        """For each local change, the sign its value takes on the mirrored side.

        Most local changes come in l-/r- pairs that mirror onto each other; the unpaired
        sideways ones (``head-trans-out``, ``nose-trans-out``, ...) mirror onto their own
        opposite. Which is which is read off the targets themselves: the mirror image of a
        change's positive target is its partner's positive target (+1) or its negative (-1).
        """
        labels = anny_model.local_change_labels
        columns = [i for i, l in enumerate(anny_model.blendshape_labels) if l.startswith("local_change:")]
        targets = anny_model.blendshapes[columns].reshape(len(labels), 2, -1, 3)  # (N, ±, V, 3)
        mirror = torch.as_tensor(self.vertex_mirror_index)
        flip = torch.tensor([-1.0, 1.0, 1.0], dtype=targets.dtype)
        signs = {}
        for index, label in enumerate(labels):
            image = targets[index, 0][mirror] * flip
            partner = targets[labels.index(_mirror_label(label))]
            scale = image.norm() + 1e-12
            same, opposite = ((image - partner[k]).norm() / scale for k in (0, 1))
            signs[label] = 1.0 if same <= opposite else -1.0
        return signs

    @staticmethod
    def _vertex_mirror_index(template: np.ndarray) -> np.ndarray:
        """For every vertex, the vertex at its mirror image across the sagittal plane (x = 0)."""
        from scipy.spatial import cKDTree

        mirrored = template * np.array([-1.0, 1.0, 1.0])
        distance, index = cKDTree(template).query(mirrored)
        if distance.max() > 1e-4:
            raise RuntimeError(f"Anny's template is not left/right symmetric (worst {distance.max():.2e} m)")
        return index

    @property
    def dtype(self) -> torch.dtype:
        return self.template_vertices.dtype

    @property
    def num_vertices(self) -> int:
        return int(self.template_vertices.shape[0])

    # ---------------------------------------------------------------- params
    def neutral_params(self, num_frames: int = 1, requires_grad: bool = False) -> HumanParams:
        """The average phenotype (0.5), no local change, neutral face, rest pose at the origin."""
        values = {}
        for group in PARAM_GROUPS:
            shape = self.param_shapes[group.name]
            full_shape = (num_frames, *shape) if group.per_frame else shape
            values[group.name] = torch.zeros(full_shape, dtype=self.dtype)
        values["body_shape"][:NUM_PHENOTYPES] = 0.5
        params = HumanParams(**values)
        if requires_grad:
            params = params.map(lambda t: t.clone().requires_grad_(True))
        return params

    def validate(self, params: HumanParams, check_ranges: bool = True) -> None:
        """Raise ParamsError naming the parameter when a shape, dtype, value or range is wrong."""
        # F is what most per-frame groups agree on, so the odd one out is the one reported.
        leading = [getattr(params, g.name).shape[0] for g in PARAM_GROUPS
                   if g.per_frame and isinstance(getattr(params, g.name), torch.Tensor) and getattr(params, g.name).dim()]
        frames = max(set(leading), key=leading.count) if leading else None
        for group in PARAM_GROUPS:
            value = getattr(params, group.name)
            expected = self.param_shapes[group.name]
            expected_text = (f"(F, {', '.join(map(str, expected))})" if group.per_frame
                             else f"({', '.join(map(str, expected))},)" if len(expected) == 1 else str(expected))
            if not isinstance(value, torch.Tensor):
                raise ParamsError(f"parameter '{group.name}' must be a torch.Tensor of shape {expected_text}, "
                                  f"got {type(value).__name__}")
            if not value.is_floating_point():
                raise ParamsError(f"parameter '{group.name}' must be a floating-point tensor, got {value.dtype}")
            shape_ok = (value.dim() == len(expected) + 1 and tuple(value.shape[1:]) == expected
                        and value.shape[0] == frames) if group.per_frame else tuple(value.shape) == expected
            if not shape_ok:
                raise ParamsError(f"parameter '{group.name}' must have shape {expected_text} with F = {frames} "
                                  f"frames, got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise ParamsError(f"parameter '{group.name}' holds NaN or infinite values")
            bounds = self.param_range(group.name) if check_ranges else None
            if bounds is not None:
                low, high = (b.to(value.device, value.dtype) for b in bounds)
                tolerance = 1e-5
                bad = (value < low - tolerance) | (value > high + tolerance)
                if bad.any():
                    position = bad.nonzero()[0].tolist()
                    entry = position[-1]
                    label = self.param_labels.get(group.name, [])[entry] if group.name in self.param_labels else entry
                    raise ParamsError(
                        f"parameter '{group.name}' entry '{label}' = {value[tuple(position)].item():.4g} is outside "
                        f"its range [{low[entry].item():g}, {high[entry].item():g}]")

    def mirror(self, params: HumanParams) -> HumanParams:
        """The left/right mirror image of ``params`` across the model's sagittal plane (x = 0)."""
        def swap(values: torch.Tensor, labels: list[str], axis: int) -> torch.Tensor:
            order = [labels.index(_mirror_label(label)) for label in labels]
            return values.index_select(axis, torch.as_tensor(order, device=values.device))

        def shape(values: torch.Tensor, labels: list[str]) -> torch.Tensor:
            signs = [self._shape_mirror_sign.get(label, 1.0) for label in labels]
            return swap(values, labels, 0) * torch.tensor(signs, dtype=values.dtype, device=values.device)

        flip_rotation = torch.tensor([1.0, -1.0, -1.0], dtype=params.transl.dtype, device=params.transl.device)

        def rotations(values, labels):
            return swap(values, labels, 1) * flip_rotation

        lh, rh = params.left_hand_pose, params.right_hand_pose
        return HumanParams(
            body_shape=shape(params.body_shape, self.body_shape_labels),
            face_shape=shape(params.face_shape, self.face_shape_labels),
            hand_shape=shape(params.hand_shape, self.hand_shape_labels),
            expression=swap(params.expression, self.expression_labels, 1),
            tongue=rotations(params.tongue, self.tongue_joint_labels),
            global_orient=params.global_orient * flip_rotation,
            transl=params.transl * torch.tensor([-1.0, 1.0, 1.0], dtype=params.transl.dtype,
                                                device=params.transl.device),
            body_pose=rotations(params.body_pose, self.body_joint_labels),
            left_hand_pose=rh * flip_rotation,
            right_hand_pose=lh * flip_rotation,
            eye_pose=rotations(params.eye_pose, self.eye_joint_labels),
        )

    # ----------------------------------------------------------------- forward
    def identity_coefficients(self, params: HumanParams) -> torch.Tensor:
        """(1, K) coefficients of the identity blendshapes: Anny's phenotype basis, then local changes.

        The same coefficients as ``Anny._get_phenotype_blendshape_coefficients``, whose local
        changes are written one column at a time (254 autograd nodes per pass); here they are
        one vectorised split into (positive, negative) target weights.
        """
        from anny.models.phenotype import phenotype_blendshape_weights

        anny_model = self.anny
        phenotypes = params.body_shape[:NUM_PHENOTYPES][None].to(anny_model.dtype)
        phenotype_weights = phenotype_blendshape_weights(
            phenotypes, anny_model.phenotype_labels, anny_model.anchors,
            anny_model.stacked_phenotype_blend_shapes_mask, extrapolate=anny_model.extrapolate_phenotypes)
        if anny_model.phenotype_blendshape_projection is not None:
            phenotype_weights = phenotype_weights @ anny_model.phenotype_blendshape_projection
        local = torch.cat([params.body_shape[NUM_PHENOTYPES:], params.face_shape, params.hand_shape])
        local = local.new_zeros(self._anny_local_change_count).index_put((self._local_change_positions,), local)
        # Anny's split, gradient 1 at zero on the positive side so no local change is ever dead.
        split = torch.stack([local * (local >= 0), -local * (local < 0)], dim=1).reshape(1, -1)
        return torch.cat([phenotype_weights.to(self.dtype), split], dim=1)

    def _pose_rotvecs_anny(self, params: HumanParams) -> torch.Tensor:
        """(F, J, 3) bone rotations in Anny's axes and bone order (root: identity)."""
        frames = params.num_frames
        root = params.body_pose.new_zeros(frames, 1, 3)
        stacked = torch.cat([root, params.body_pose, params.left_hand_pose, params.right_hand_pose,
                             params.tongue, params.eye_pose], dim=1)[:, self._pose_order]
        # A rotation vector changes frame like any vector: r_anny = Aᵀ r_model, as rows r @ A.
        return stacked @ self.anny_to_model

    def forward(self, params: HumanParams, landmark_sets: tuple[LandmarkSet, ...] | list[LandmarkSet] = (),
                vertices: bool = True, validate: bool = True) -> ModelOutput:
        """Pose the model.

        Args:
            params: parameters over F frames.
            landmark_sets: sets whose points to return in ``ModelOutput.landmarks``.
            vertices: skin the whole mesh; with False only the landmark vertices are skinned.
            validate: check shapes and ranges first (fitters turn it off in their inner loop).
        """
        if validate:
            self.validate(params)
        frames = params.num_frames
        identity = self.identity_coefficients(params)  # (1, K)
        expression = params.expression  # (F, E)

        heads, rest_rotations = self._rest_skeleton(identity, expression)
        rotations, positions = self._forward_kinematics(roma.rotvec_to_rotmat(self._pose_rotvecs_anny(params)), heads)
        # Skinning transforms T_c = [G_c | w_c - G_c h_c]: rest → posed, in Anny's frame.
        transforms = roma.Rigid(rotations, positions - (rotations @ heads[..., None])[..., 0]).to_homogeneous()
        poses = roma.Rigid(rotations @ rest_rotations, positions).to_homogeneous()  # posed bone frames

        # World placement: x_world = R_g A x_anny + t (the root sits at the origin of Anny's posed frame).
        to_world = roma.rotvec_to_rotmat(params.global_orient) @ self.anny_to_model  # (F, 3, 3)

        def place(points):
            return points @ to_world.transpose(1, 2) + params.transl[:, None, :]

        joint_transforms = roma.Rigid(to_world[:, None] @ poses[..., :3, :3],
                                      place(poses[..., :3, 3])).to_homogeneous()
        output = ModelOutput(vertices=None, joints=joint_transforms[..., :3, 3], joint_transforms=joint_transforms)

        if vertices:
            rest = self.template_vertices + torch.einsum("k,kvd->vd", identity[0], self.identity_blendshapes)
            rest = rest.expand(frames, -1, -1).index_add(
                1, self.expression_vertex_indices,
                torch.einsum("fe,evd->fvd", expression, self.expression_blendshapes_moved))
            from anny.skinning.warp_skinning import linear_blend_skinning

            skinned = linear_blend_skinning(rest, self.vertex_bone_weights[None], self.vertex_bone_indices[None],
                                            transforms)
            output.vertices = place(skinned)
            for landmark_set in landmark_sets:
                output.landmarks[landmark_set.name] = landmark_set.points(output.vertices)
            return output

        if landmark_sets:
            subset = self._landmark_subset(tuple(landmark_sets))
            rest = (subset.template + torch.einsum("k,kvd->vd", identity[0], subset.identity)
                    + torch.einsum("fe,evd->fvd", expression, subset.expression))
            blend = torch.cat([torch.einsum("vj,fjab->fvab", skin_weights, transforms[:, bones, :3, :])
                               for bones, skin_weights in subset.groups], dim=1)  # (F, n, 3, 4)
            skinned = place(torch.einsum("fvab,fvb->fva", blend[..., :3], rest) + blend[..., 3])
            # Every landmark of every set at once, as one sparse (ΣL, n) product.
            points = torch.sparse.mm(subset.combination, skinned.permute(1, 0, 2).reshape(skinned.shape[1], -1))
            points = points.reshape(-1, frames, 3).permute(1, 0, 2)
            for landmark_set, rows in zip(landmark_sets, subset.set_rows):
                output.landmarks[landmark_set.name] = points[:, rows]
        return output

    def _rest_skeleton(self, identity: torch.Tensor, expression: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest bone heads (F, J, 3) and rest bone orientations (F, J, 3, 3), in Anny's frame.

        The identity sets them once; the few bones expressions move (neck and tongue) are
        recomputed per frame. Orientations follow Anny's Blender convention (head→tail and
        roll), the root's being the identity.
        """
        import anny.utils.kinematics as kinematics

        def orientations(heads, tails, rolls):
            return kinematics.get_bone_poses(heads, tails, rolls, y_axis=self.y_axis,
                                             degenerate_rotation=self.degenerate_rotation)[..., :3, :3]

        heads = self.template_bone_heads + torch.einsum("k,kjd->jd", identity[0], self.identity_bone_heads_blendshapes)
        tails = self.template_bone_tails + torch.einsum("k,kjd->jd", identity[0], self.identity_bone_tails_blendshapes)
        rest = orientations(heads[None], tails[None], self.bone_rolls_rotmat)
        rest = torch.cat([torch.eye(3, dtype=self.dtype, device=heads.device)[None, None], rest[:, 1:]], dim=1)
        moved = self.expression_moved_bones
        frames = expression.shape[0]
        moved_heads = heads[moved] + torch.einsum("fe,ejd->fjd", expression, self.expression_bone_heads_blendshapes)
        moved_tails = tails[moved] + torch.einsum("fe,ejd->fjd", expression, self.expression_bone_tails_blendshapes)
        moved_rest = orientations(moved_heads, moved_tails, self.bone_rolls_rotmat[:, moved].expand(frames, -1, -1, -1))
        return (heads.expand(frames, -1, -1).index_copy(1, moved, moved_heads),
                rest.expand(frames, -1, -1, -1).index_copy(1, moved, moved_rest))

    def _forward_kinematics(self, rotations: torch.Tensor, heads: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Accumulated rotations G (F, J, 3, 3) and posed bone heads w (F, J, 3).

        In the ``local-ref`` parameterisation each bone's rotation D_c acts in world-aligned
        rest axes, so the chain reduces to G_c = G_p D_c and w_c = w_p + G_p (h_c - h_p), the
        root staying at the origin; the rest orientations cancel out of the skinning. This is
        what ``anny.utils.kinematics.forward_kinematic`` computes on 4x4 matrices (checked in
        tests/test_model.py); written on 3x3 rotations and batched matmuls it is 1.6x faster
        for 16 frames and 2.4x for 100 on the CPU (benchmarks/kinematics_speed.py), which
        matters because fitting runs it thousands of times.
        """
        local, order, inverse, _ = self.kinematic_chain_indices
        rotations, heads = rotations[:, order], heads[:, order]
        accumulated, positions = [rotations[:, :1]], [torch.zeros_like(heads[:, :1])]
        previous = (0, 1)
        for first, last in self.kinematic_chain_levels[1:]:
            parents = local[first:last]
            parent_rotation = accumulated[-1][:, parents]
            parent_heads = heads[:, previous[0]:previous[1]][:, parents]
            accumulated.append(parent_rotation @ rotations[:, first:last])
            offsets = (parent_rotation @ (heads[:, first:last] - parent_heads)[..., None])[..., 0]
            positions.append(positions[-1][:, parents] + offsets)
            previous = (first, last)
        return torch.cat(accumulated, dim=1)[:, inverse], torch.cat(positions, dim=1)[:, inverse]

    def _bone_part(self, bone: int) -> str:
        """The body part a bone belongs to, for grouping landmark vertices (see ``_landmark_subset``)."""
        label = self.bone_labels[bone]
        if label in self.left_hand_joint_labels or label == "wrist.L":
            return "left_hand"
        if label in self.right_hand_joint_labels or label == "wrist.R":
            return "right_hand"
        if label in (HEAD_BONE, *EYE_BONES) or label.startswith(("neck", "tongue")):
            return "head"
        return "body"

    def _landmark_subset(self, landmark_sets: tuple[LandmarkSet, ...]) -> _LandmarkSubset:
        """Model data restricted to the vertices the landmark sets use (computed once per combination).

        Vertices are grouped by the body part of their main bone, and each group is skinned by
        a dense product over only the bones it uses: face vertices touch a handful of bones,
        so one dense product over every bone would cost ~10x more, and a per-vertex gather of
        bone transforms more still.
        """
        key = tuple(s.fingerprint for s in landmark_sets)
        if key in self._subset_cache:
            return self._subset_cache[key]
        for landmark_set in landmark_sets:
            if landmark_set.num_vertices != self.num_vertices:
                raise ValueError(f"landmark set '{landmark_set.name}' is defined on {landmark_set.num_vertices} "
                                 f"vertices, the model has {self.num_vertices}")
        used = np.unique(np.concatenate([s.vertex_indices.ravel() for s in landmark_sets]))
        weights = self.vertex_bone_weights[torch.as_tensor(used)]
        indices = self.vertex_bone_indices[torch.as_tensor(used)].long()
        parts = np.array([self._bone_part(int(indices[i, weights[i].argmax()])) for i in range(len(used))])
        used = np.concatenate([used[parts == part] for part in sorted(set(parts))])
        groups, start = [], 0
        for part in sorted(set(parts)):
            rows = torch.as_tensor(used[start:start + int((parts == part).sum())])
            group_weights, group_indices = self.vertex_bone_weights[rows], self.vertex_bone_indices[rows].long()
            bones = torch.unique(group_indices[group_weights > 0])
            dense = torch.zeros(len(rows), len(self.bone_labels), dtype=self.dtype)
            dense.scatter_add_(1, group_indices, group_weights)
            groups.append((bones, dense[:, bones]))
            start += len(rows)
        used_t = torch.as_tensor(used)
        position = {int(v): i for i, v in enumerate(used)}
        bounds = np.cumsum([0] + [len(s) for s in landmark_sets])
        rows = np.concatenate([np.repeat(np.arange(len(s)) + offset, s.vertex_indices.shape[1])
                               for s, offset in zip(landmark_sets, bounds)])
        columns = np.concatenate([np.vectorize(position.__getitem__)(s.vertex_indices).ravel() for s in landmark_sets])
        combination = torch.sparse_coo_tensor(
            torch.as_tensor(np.stack([rows, columns])),
            torch.as_tensor(np.concatenate([s.weights.ravel() for s in landmark_sets]), dtype=self.dtype),
            size=(int(bounds[-1]), len(used)), check_invariants=True).coalesce()
        subset = _LandmarkSubset(
            template=self.template_vertices[used_t], identity=self.identity_blendshapes[:, used_t],
            expression=self.expression_blendshapes[:, used_t], groups=groups, combination=combination,
            set_rows=[slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])])
        self._subset_cache[key] = subset
        return subset


@dataclass
class _LandmarkSubset:
    """Model data for the vertices a combination of landmark sets uses (n of them).

    template (n, 3), identity (K, n, 3), expression (E, n, 3); groups: per body part, the
    bones its vertices use (Jg,) and their dense skinning weights (ng, Jg), in row order;
    combination: sparse (ΣL, n) landmark weights of all sets stacked; set_rows: each set's rows.
    """

    template: torch.Tensor
    identity: torch.Tensor
    expression: torch.Tensor
    groups: list[tuple[torch.Tensor, torch.Tensor]]
    combination: torch.Tensor
    set_rows: list[slice]
