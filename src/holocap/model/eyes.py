"""Where the eyelids meet the eyeballs: the geometry of the fit's eyelid/eyeball intersection term.

Each eyeball of Anny's mesh is a rigid 72-vertex sphere that moves with its eye bone (gaze); the
eyelid skin around it is moved by the expression blendshapes. ``eye_contact`` describes both as
landmark sets the model poses like any other (``HumanModel.forward(landmark_sets=...)``):

* per eye, its centre as an affine combination of 4 of its vertices (exact under any rigid motion
  and any uniform scaling, which is how identity changes it) and those 4 vertices, whose distance
  to the centre is the radius;
* the eyelid vertices: skin vertices that expressions move, that come within ``band`` of an
  eyeball's sphere at rest or under any single expression at full weight, and that expressions
  together could push deeper than allowed (below), most at risk first.

Anny's artists did not keep the lids outside the sphere: at full eyeBlink some lid vertices sink
up to ~2 mm into it (docs/CAPTURE.md). A term that forbade any penetration would fight the blink
itself, so each lid vertex is allowed the deepest penetration the artist's own shapes give it (at
rest, or any one expression at full weight); the term acts only beyond that, where combinations
of expressions or shapes push a lid through the eyeball.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from trimesh.nsphere import fit_nsphere

from holocap.model.human_model import EYE_BONES, HumanModel
from holocap.model.landmarks import LandmarkSet

# Skin vertices closer than this to an eyeball's sphere (at rest or under one expression) are
# eyelid vertices.
EYELID_BAND_M = 2.0e-3
# An eyelid vertex is kept if expressions together can push it this much deeper than allowed.
REACH_MARGIN_M = 0.25e-3


@dataclass(frozen=True)
class EyeContact:
    """The eyes' contact geometry (``eye_contact``).

    eyeballs: per eye (left, then right) its centre and 4 points on its sphere: 10 points.
    eyelids: the V eyelid vertices.
    lid_eye: (V,) int64, the eye (0 left, 1 right) each eyelid vertex belongs to.
    allowance: (V,) metres, how deep each eyelid vertex may sink into its eyeball's sphere (≥ 0).
    """

    eyeballs: LandmarkSet
    eyelids: LandmarkSet
    lid_eye: np.ndarray
    allowance: np.ndarray

    def spheres(self, eyeball_points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Centres (F, 2, 3) and radii (F, 2) from the posed ``eyeballs`` points (F, 10, 3)."""
        points = eyeball_points.reshape(eyeball_points.shape[0], 2, 5, 3)
        centres = points[:, :, 0]
        return centres, (points[:, :, 1:] - centres[:, :, None]).norm(dim=-1).mean(-1)

    def penetration(self, eyeball_points: torch.Tensor, eyelid_points: torch.Tensor) -> torch.Tensor:
        """(F, V) metres: how far each eyelid vertex (F, V, 3) lies inside its eyeball's sphere
        (negative: outside)."""
        centres, radii = self.spheres(eyeball_points)
        eye = torch.as_tensor(self.lid_eye)
        return radii[:, eye] - (eyelid_points - centres[:, eye]).norm(dim=-1)


def _centre_as_affine_combination(points: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4 of the sphere's points (indices into ``points``) spread around it, and the weights (summing
    to 1) that combine them into ``centre``: a tetrahedron of extreme points, well conditioned."""
    directions = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    chosen = np.array([int(np.argmax((points - centre) @ d)) for d in directions])
    corners = points[chosen]
    system = np.concatenate([corners.T, np.ones((1, 4))])  # [corners; 1] w = [centre; 1]
    return chosen, np.linalg.solve(system, np.r_[centre, 1.0])


def eye_contact(model: HumanModel, band: float = EYELID_BAND_M, max_points: int = 64) -> EyeContact:
    """The eyes' contact geometry on ``model``'s neutral body (module docstring), with at most
    ``max_points`` eyelid vertices per eye: those expressions could push deepest beyond their allowance."""
    expressions = len(model.expression_labels)
    params = model.neutral_params(expressions + 1)
    params = params.replace(expression=torch.cat([params.expression[:1], torch.eye(expressions)]).to(
        params.expression.dtype))
    with torch.no_grad():
        vertices = model(params).vertices.double().numpy()  # (1 + E, N, 3): rest, then each expression at 1
    eyeball_indices, eyeball_weights, depth = [], [], []
    for eye in EYE_BONES:
        indices = model.eyeball_vertices[eye]
        chosen, weights = _centre_as_affine_combination(vertices[0, indices], fit_nsphere(vertices[0, indices])[0])
        corners = indices[chosen]
        eyeball_indices += [corners] + [np.full(4, vertex) for vertex in corners]
        eyeball_weights += [weights] + [np.eye(4)[0]] * 4
        # The sphere as the fit will see it (EyeContact.spheres), and every vertex's depth into it
        # at rest and under each expression: (1 + E, N).
        centre = vertices[:, corners].transpose(0, 2, 1) @ weights  # (1 + E, 3)
        radius = np.linalg.norm(vertices[:, corners] - centre[:, None], axis=-1).mean(-1)
        depth.append(radius[:, None] - np.linalg.norm(vertices - centre[:, None], axis=-1))
    labels = [f"{eye}:{point}" for eye in EYE_BONES for point in ("centre", "surface0", "surface1", "surface2",
                                                                     "surface3")]
    eyeballs = LandmarkSet("eyeballs", tuple(labels), np.stack(eyeball_indices), np.stack(eyeball_weights),
                           model.num_vertices)
    depth = np.stack(depth, axis=-1)  # (1 + E, N, 2)
    nearest_eye = depth.max(axis=0).argmax(axis=-1)  # (N,)
    depth_of_eye = depth[:, np.arange(model.num_vertices), nearest_eye]  # (1 + E, N)
    deepest = depth_of_eye.max(axis=0)  # over rest and the expressions
    # Only skin the expressions move can be pushed through an eyeball (the rest moves with the head,
    # as rigidly as the eyeball does), and only where expressions together can push it deeper than
    # allowed: to first order, the rest depth plus every expression's inward push at full weight.
    moving = np.zeros(model.num_vertices, bool)
    moving[model.expression_vertex_indices.numpy()] = True
    rest = depth_of_eye[0]
    reach = rest + np.clip(depth_of_eye[1:] - rest, 0.0, None).sum(0)
    # Per eye, the vertices that could go deepest beyond what they are allowed (a few hundred per
    # eye would slow the fit: 900 made the Pose2Sim demo's body stages half again as slow,
    # docs/BENCHMARKS.md).
    risk = np.where(moving & (deepest > -band), reach - np.maximum(deepest, 0.0), -np.inf)
    lids = np.sort(np.concatenate([
        [v for v in np.argsort(-np.where(nearest_eye == eye, risk, -np.inf))[:max_points] if risk[v] > REACH_MARGIN_M]
        for eye in range(len(EYE_BONES))]).astype(np.int64))
    eyelids = LandmarkSet("eyelids", tuple(f"vertex{v}" for v in lids),
                          np.repeat(lids[:, None], 4, axis=1), np.tile(np.eye(4)[0], (len(lids), 1)),
                          model.num_vertices)
    return EyeContact(eyeballs, eyelids, nearest_eye[lids].astype(np.int64), np.maximum(deepest[lids], 0.0))
