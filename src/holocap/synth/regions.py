"""Body-part segmentation labels and appearance regions on the HumanModel mesh.

Everything here depends on the topology only: parts come from each vertex's dominant skinning
bone, clothing and hair regions from the bones plus the neutral body's rest geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: Segmentation labels; 0 is "not the subject" (background, occluders, distractor).
PART_LABELS = ["background", "head", "neck", "torso", "pelvis",
               "left_upper_arm", "right_upper_arm", "left_forearm", "right_forearm", "left_hand", "right_hand",
               "left_thigh", "right_thigh", "left_shin", "right_shin", "left_foot", "right_foot"]

#: Material slots of the subject's mesh, in this order.
REGION_LABELS = ["skin", "eye", "top", "bottom", "shoes", "hair", "brows", "lips"]


def bone_part(bone: str) -> str:
    """The segmentation part a rig bone belongs to."""
    side = "left" if bone.endswith(".L") else "right"
    if bone in ("head",) or bone.startswith(("eye", "tongue")):
        return "head"
    if bone.startswith("neck"):
        return "neck"
    if bone.startswith(("spine", "clavicle", "shoulder")):
        return "torso"
    if bone.startswith(("pelvis", "root")):
        return "pelvis"
    if bone.startswith("upperarm"):
        return f"{side}_upper_arm"
    if bone.startswith("lowerarm"):
        return f"{side}_forearm"
    if bone.startswith(("wrist", "finger", "metacarpal")):
        return f"{side}_hand"
    if bone.startswith("upperleg"):
        return f"{side}_thigh"
    if bone.startswith("lowerleg"):
        return f"{side}_shin"
    if bone.startswith(("foot", "toe")):
        return f"{side}_foot"
    raise ValueError(f"no segmentation part for bone {bone!r}")


def _face_majority(vertex_values: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertex_values[faces[:, k]] for k in range(3))
    return np.where((a == b) | (a == c), a, np.where(b == c, b, a))


@dataclass
class MeshRegions:
    """Per-vertex and per-face labels of the mesh (topology constants)."""

    vertex_part: np.ndarray  # (V,) int, index into PART_LABELS (1..16)
    face_part: np.ndarray  # (T,) int
    vertex_bone: np.ndarray  # (V,) dominant bone index
    eye_dir: np.ndarray  # (V,) float, cosine to the eye's forward axis on eyeball vertices, else 0
    is_eye: np.ndarray  # (V,) bool
    brows: np.ndarray  # (V,) bool
    lips: np.ndarray  # (V,) bool
    rest_vertices: np.ndarray  # (V, 3) the neutral body in the model frame
    bone_labels: list[str]
    faces: np.ndarray

    def face_regions(self, clothing: dict) -> np.ndarray:
        """Material slot (``REGION_LABELS``) per face for a clothing spec from ``sample_appearance``."""
        part = np.array(PART_LABELS)[self.vertex_part]
        y = self.rest_vertices[:, 1]
        top_parts = {"torso"} | ({"left_upper_arm", "right_upper_arm"} if clothing["sleeves"] != "none" else set()) \
            | ({"left_forearm", "right_forearm"} if clothing["sleeves"] == "long" else set())
        bottom_parts = {"pelvis", "left_thigh", "right_thigh"} | (
            {"left_shin", "right_shin"} if clothing["legs"] == "long" else set())
        region = np.zeros(len(part), dtype=np.int64)
        region[np.isin(part, list(top_parts))] = REGION_LABELS.index("top")
        region[np.isin(part, list(bottom_parts))] = REGION_LABELS.index("bottom")
        if clothing["shoes"]:
            region[np.isin(part, ["left_foot", "right_foot"])] = REGION_LABELS.index("shoes")
        region[self.lips] = REGION_LABELS.index("lips")
        region[self.brows] = REGION_LABELS.index("brows")
        if clothing["hair"]:
            eye_y = self.rest_vertices[self.is_eye, 1].mean()
            eye_z = self.rest_vertices[self.is_eye, 2].mean()
            z = self.rest_vertices[:, 2]
            head = part == "head"
            hair = head & ((y > eye_y + clothing["hairline"]) | ((z < eye_z - 0.09) & (y > eye_y - 0.07)))
            region[hair & ~self.is_eye] = REGION_LABELS.index("hair")
        region[self.is_eye] = REGION_LABELS.index("eye")
        return _face_majority(region, self.faces)


def mesh_regions(model) -> MeshRegions:
    """Compute the labels for ``model`` (a ``HumanModel``)."""
    weights = model.vertex_bone_weights.detach().cpu().numpy()
    indices = model.vertex_bone_indices.detach().cpu().numpy()
    dominant = indices[np.arange(len(indices)), weights.argmax(axis=1)]
    labels = model.bone_labels
    part_of_bone = np.array([PART_LABELS.index(bone_part(b)) for b in labels])
    vertex_part = part_of_bone[dominant]
    faces = model.faces.cpu().numpy().astype(np.int64)
    with torch.no_grad():
        rest = model(model.neutral_params(1)).vertices[0].double().numpy()
    eye_dir = np.zeros(len(rest))
    is_eye = np.zeros(len(rest), dtype=bool)
    for bone in ("eye.L", "eye.R"):
        members = dominant == labels.index(bone)
        centre = rest[members].mean(axis=0)
        offset = rest[members] - centre
        eye_dir[members] = offset[:, 2] / np.linalg.norm(offset, axis=1).clip(1e-9)
        is_eye |= members
    eye_y, eye_z = rest[is_eye, 1].mean(), rest[is_eye, 2].max()
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    head = vertex_part == PART_LABELS.index("head")
    brows = head & ~is_eye & (y > eye_y + 0.014) & (y < eye_y + 0.024) & (np.abs(x) > 0.012) & (np.abs(x) < 0.052) \
        & (z > eye_z - 0.015)
    expression_labels = model.expression_labels
    lips = np.zeros(len(rest), dtype=bool)
    if "mouthPucker" in expression_labels:
        pucker = model.expression_blendshapes[expression_labels.index("mouthPucker")].detach().double().numpy()
        moved = np.linalg.norm(pucker, axis=1)
        lips = head & (moved > 0.7 * moved.max()) & (y < eye_y - 0.04)
    return MeshRegions(vertex_part=vertex_part, face_part=_face_majority(vertex_part, faces), vertex_bone=dominant,
                       eye_dir=eye_dir, is_eye=is_eye, brows=brows, lips=lips, rest_vertices=rest,
                       bone_labels=list(labels), faces=faces)


__all__ = ["PART_LABELS", "REGION_LABELS", "MeshRegions", "mesh_regions", "bone_part"]
