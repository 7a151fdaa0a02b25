"""HumanModel: gradients, symmetry, locality of expression/tongue/gaze, landmarks, validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from holocap.model import HumanParams, LandmarkSet, ParamsError, ParamsFileError
from holocap.model.body_joints import JOINT_BONES, body_joint_set
from holocap.model.params import PARAM_GROUPS
from holocap.model.sampling import random_params


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalised winding number of each point w.r.t. a triangle mesh (van Oosterom–Strackee).

    ~1 inside a closed surface, ~0 outside; robust to the small holes of a scanned-style mesh.
    """
    result = []
    for point in points:
        a, b, c = (vertices[faces[:, k]] - point for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        numerator = np.einsum("ij,ij->i", a, np.cross(b, c))
        denominator = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
                       + np.einsum("ij,ij->i", c, a) * lb)
        result.append(abs(2.0 * np.arctan2(numerator, denominator).sum() / (4 * np.pi)))
    return np.asarray(result)


def test_parameter_groups_have_the_documented_sizes(model):
    shapes = model.param_shapes
    assert shapes["expression"] == (52,) and "tongueOut" in model.expression_labels
    assert shapes["tongue"][0] * 3 >= 6
    assert shapes["left_hand_pose"][0] >= 15 and shapes["right_hand_pose"][0] >= 15
    assert shapes["eye_pose"] == (2, 3)
    assert model.num_vertices == 13718
    labels = set(model.body_shape_labels) | set(model.face_shape_labels) | set(model.hand_shape_labels)
    assert len(labels) == shapes["body_shape"][0] + shapes["face_shape"][0] + shapes["hand_shape"][0]
    assert any(label.startswith("nose") for label in model.face_shape_labels)
    assert all("hand" in label for label in model.hand_shape_labels)


def test_gradients_reach_every_parameter_group(model, generator):
    params = random_params(model, 3, generator, pose_std=0.2)
    params = params.map(lambda t: t.clone().requires_grad_(True))
    joints = body_joint_set()
    output = model(params, landmark_sets=[joints])
    weights = torch.randn(output.vertices.shape, generator=generator)
    loss = (output.vertices * weights).sum() + output.landmarks["body_joints"].square().sum()
    loss.backward()
    for name, value in params.tensors().items():
        assert value.grad is not None, name
        assert torch.isfinite(value.grad).all(), name
        assert value.grad.abs().sum() > 0, f"no gradient reaches '{name}'"


def test_landmarks_only_pass_matches_full_mesh_and_is_differentiable(model, generator):
    params = random_params(model, 4, generator).map(lambda t: t.clone().requires_grad_(True))
    joints = body_joint_set()
    full = model(params, landmark_sets=[joints])
    sparse = model(params, landmark_sets=[joints], vertices=False)
    assert sparse.vertices is None
    torch.testing.assert_close(sparse.landmarks["body_joints"], full.landmarks["body_joints"], atol=2e-5, rtol=0)
    sparse.landmarks["body_joints"].sum().backward()
    assert params.body_shape.grad.abs().sum() > 0 and params.body_pose.grad.abs().sum() > 0


def test_mirrored_parameters_mirror_the_mesh(model, generator):
    params = random_params(model, 2, generator, pose_std=0.3)
    with torch.no_grad():
        vertices = model(params).vertices
        mirrored = model(model.mirror(params)).vertices
    expected = vertices[:, model.vertex_mirror_index] * torch.tensor([-1.0, 1.0, 1.0])
    assert (mirrored - expected).norm(dim=-1).max() < 1e-3  # metres: within 1 mm


def test_mirror_is_an_involution(model, generator):
    params = random_params(model, 1, generator)
    twice = model.mirror(model.mirror(params))
    for name, value in params.tensors().items():
        torch.testing.assert_close(getattr(twice, name), value, msg=name)


def head_and_neck_vertices(model) -> torch.Tensor:
    """Vertices skinned to the head, neck, eyes or tongue: the region the paper's face model covers."""
    region = [i for i, b in enumerate(model.bone_labels)
              if b in ("head", "neck01", "neck02", "neck03", "eye.L", "eye.R") or b.startswith("tongue")]
    on_region = torch.isin(model.vertex_bone_indices, torch.tensor(region)) & (model.vertex_bone_weights > 0)
    return on_region.any(dim=1)


def moved_vertices(model, params, **changes) -> torch.Tensor:
    with torch.no_grad():
        before = model(params).vertices
        after = model(params.replace(**changes)).vertices
    return ((after - before).norm(dim=-1) > 1e-6).any(dim=0)


def test_expression_and_tongue_move_only_head_vertices(model, generator):
    params = random_params(model, 1, generator, pose_std=0.1)
    head = head_and_neck_vertices(model)
    assert head.sum() < 0.5 * model.num_vertices
    for index, label in enumerate(model.expression_labels):
        expression = params.expression.clone()
        expression[:, index] = 1.0 - expression[:, index]
        moved = moved_vertices(model, params, expression=expression)
        assert moved.any(), f"expression '{label}' moves nothing"
        assert not (moved & ~head).any(), f"expression '{label}' moves vertices outside the head"
    for bone in range(params.tongue.shape[1]):
        tongue = params.tongue.clone()
        tongue[:, bone] += 0.3
        moved = moved_vertices(model, params, tongue=tongue)
        assert moved.any() and not (moved & ~head).any(), model.tongue_joint_labels[bone]


def test_eye_rotation_moves_only_the_eyeballs(model, generator):
    params = random_params(model, 1, generator, pose_std=0.1)
    for eye in range(2):
        eye_pose = params.eye_pose.clone()
        eye_pose[:, eye] += torch.tensor([0.2, 0.3, 0.0])
        moved = moved_vertices(model, params, eye_pose=eye_pose)
        bone = model.bone_labels.index(model.eye_joint_labels[eye])
        eyeball = ((model.vertex_bone_indices == bone) & (model.vertex_bone_weights > 0.999)).any(dim=1)
        assert 50 < moved.sum() < 200
        assert torch.equal(moved, eyeball)


def test_body_joint_landmarks_lie_inside_the_mesh(model, generator):
    joints = body_joint_set()
    assert set(joints.labels) == set(JOINT_BONES)
    params = random_params(model, 2, generator, pose_std=0.15)
    with torch.no_grad():
        output = model(params, landmark_sets=[joints])
    faces = model.faces.numpy()
    for frame in range(2):
        vertices = output.vertices[frame].double().numpy()
        points = output.landmarks["body_joints"][frame].double().numpy()
        winding = winding_numbers(points, vertices, faces)
        assert (winding > 0.5).all(), dict(zip(joints.labels, winding.round(2)))
        # ...and close to the rig joint each stands for.
        rig = output.joints[frame, [model.bone_labels.index(JOINT_BONES[j]) for j in joints.labels]].numpy()
        assert np.median(np.linalg.norm(points - rig, axis=1)) < 0.03


def test_world_placement(model, generator):
    params = random_params(model, 2, generator)
    output = model(params)
    torch.testing.assert_close(output.joints[:, 0], params.transl, atol=1e-5, rtol=0)
    neutral = model(model.neutral_params(1)).vertices[0]
    height = neutral[:, 1].max() - neutral[:, 1].min()
    assert 1.4 < height < 2.0  # y is up, metres
    nose_side = neutral[neutral[:, 1] > neutral[:, 1].max() - 0.15]
    assert nose_side[:, 2].max() > 0.05  # the face looks along +z


@pytest.mark.parametrize("name", [g.name for g in PARAM_GROUPS])
def test_wrong_shape_names_the_parameter(model, name):
    params = model.neutral_params(2)
    bad = torch.zeros(5, 7)
    with pytest.raises(ParamsError, match=f"'{name}'.*shape"):
        model(params.replace(**{name: bad}))


def test_out_of_range_and_bad_dtype_are_refused(model):
    params = model.neutral_params(1)
    expression = params.expression.clone()
    expression[0, model.expression_labels.index("jawOpen")] = 1.7
    with pytest.raises(ParamsError, match=r"'expression' entry 'jawOpen'.*\[0, 1\]"):
        model(params.replace(expression=expression))
    body = params.body_shape.clone()
    body[model.body_shape_labels.index("height")] = -0.2
    with pytest.raises(ParamsError, match=r"'body_shape' entry 'height'"):
        model(params.replace(body_shape=body))
    with pytest.raises(ParamsError, match="'transl'.*floating"):
        model(params.replace(transl=torch.zeros(1, 3, dtype=torch.int64)))
    with pytest.raises(ParamsError, match="'body_pose'.*NaN"):
        model(params.replace(body_pose=torch.full_like(params.body_pose, float("nan"))))


def test_params_file_round_trip_and_errors(model, generator, tmp_path):
    params = random_params(model, 3, generator)
    path = tmp_path / "params.npz"
    params.save(path, labels=model.param_labels)
    loaded = HumanParams.load(path)
    for name, value in params.tensors().items():
        torch.testing.assert_close(getattr(loaded, name), value)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ParamsFileError, match="broken.npz"):
        HumanParams.load(broken)
    arrays = dict(np.load(path))
    del arrays["body_pose"]
    np.savez(tmp_path / "missing.npz", **arrays)
    with pytest.raises(ParamsFileError, match="missing.npz.*'body_pose'"):
        HumanParams.load(tmp_path / "missing.npz")


def test_landmark_set_validation_and_round_trip(tmp_path):
    good = LandmarkSet("demo", ("a", "b"), np.array([[0, 1, 2, 3], [4, 4, 4, 4]]),
                       np.array([[0.25, 0.25, 0.25, 0.25], [1.0, 0.0, 0.0, 0.0]]), num_vertices=10)
    good.save(tmp_path / "demo.npz")
    loaded = LandmarkSet.load(tmp_path / "demo.npz")
    assert loaded.labels == good.labels and loaded.fingerprint == good.fingerprint
    from holocap.model import LandmarkSetError

    with pytest.raises(LandmarkSetError, match="'a' sum to"):
        LandmarkSet("demo", ("a",), np.array([[0, 1]]), np.array([[0.5, 0.6]]), num_vertices=10)
    with pytest.raises(LandmarkSetError, match=r"\[0, 10\)"):
        LandmarkSet("demo", ("a",), np.array([[0, 11]]), np.array([[0.5, 0.5]]), num_vertices=10)


def test_matches_raw_anny_forward(model, generator):
    """Same shape and pose through Anny's own forward pass: same joints, same skin away from the eyes."""
    import roma

    params = random_params(model, 3, generator, pose_std=0.3)
    params = params.replace(expression=torch.zeros_like(params.expression),
                            global_orient=torch.zeros_like(params.global_orient),
                            transl=torch.zeros_like(params.transl))
    with torch.no_grad():
        ours = model(params)
        anny_rotations = roma.rotvec_to_rotmat(model._pose_rotvecs_anny(params)).double()
        deltas = roma.Rigid(anny_rotations, torch.zeros(*anny_rotations.shape[:2], 3, dtype=torch.float64))
        local = torch.zeros(len(model.anny.local_change_labels), dtype=torch.float64)
        local[model._local_change_positions] = torch.cat(
            [params.body_shape[6:], params.face_shape, params.hand_shape]).double()
        reference = model.anny(deltas.to_homogeneous(), phenotype_kwargs=params.body_shape[None, :6].double(),
                               local_changes_kwargs=local[None])
    to_model = model.anny_to_model.double()
    joints = reference["bone_poses"][..., :3, 3] @ to_model.T
    torch.testing.assert_close(ours.joints.double(), joints, atol=1e-5, rtol=0)
    original_eye_bones = torch.isin(model.anny.vertex_bone_indices.long(),
                                    torch.tensor([model.bone_labels.index(e) for e in ("eye.L", "eye.R")]))
    away_from_eyes = ~(original_eye_bones & (model.anny.vertex_bone_weights > 0)).any(dim=1)
    vertices = reference["vertices"] @ to_model.T
    torch.testing.assert_close(ours.vertices.double()[:, away_from_eyes], vertices[:, away_from_eyes],
                               atol=2e-5, rtol=0)


def test_the_symmetry_edits_answer_real_asymmetries_of_annys_targets(model):
    """What MODEL.md says of Anny's data: its ARKit targets are symmetric only to ~2 mm, and the
    excluded sideways shifts of midline parts are asymmetric by a large share of their size."""
    from holocap.model.human_model import EXCLUDED_LOCAL_CHANGES, _mirror_label

    anny = model.anny
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=anny.blendshapes.dtype)
    mirror = model.vertex_mirror_index
    labels = anny.blendshape_labels

    def mirror_residual(row: int, partner_row: int) -> tuple[float, float]:
        image = anny.blendshapes[row][mirror] * flip
        return float((image - anny.blendshapes[partner_row]).norm(dim=-1).max()), \
            float(anny.blendshapes[row].norm(dim=-1).max())

    actions = [label.split(":")[1] for label in labels if label.startswith("facial_action:")]
    rows = {label.split(":")[1]: i for i, label in enumerate(labels) if label.startswith("facial_action:")}
    worst = max(mirror_residual(rows[a], rows[_mirror_label(a)])[0] for a in actions)
    assert 1e-3 < worst < 3e-3  # metres
    local = [i for i, label in enumerate(labels) if label.startswith("local_change:")]
    names = anny.local_change_labels
    shares = []
    for index, name in enumerate(names):
        if EXCLUDED_LOCAL_CHANGES.match(name):
            # A sideways shift mirrors onto its own opposite (the negative target).
            residual, size = mirror_residual(local[2 * index], local[2 * index + 1])
            shares.append(residual / size)
    assert len(shares) == 7 and max(shares) > 0.3


def test_the_eye_contact_spheres_follow_the_eyeballs_and_allow_the_artists_shapes(model, generator):
    from trimesh.nsphere import fit_nsphere

    from holocap.model.eyes import eye_contact

    contact = eye_contact(model)
    assert len(contact.eyelids) == 128 and np.bincount(contact.lid_eye).tolist() == [64, 64]
    params = random_params(model, 3, generator).replace(eye_pose=0.4 * torch.randn(3, 2, 3, generator=generator))
    with torch.no_grad():
        output = model(params, landmark_sets=[contact.eyeballs, contact.eyelids])
    centres, radii = contact.spheres(output.landmarks["eyeballs"])
    for frame in range(3):
        for side, eye in enumerate(("eye.L", "eye.R")):
            centre, radius, _ = fit_nsphere(output.vertices[frame, model.eyeball_vertices[eye]].double().numpy())
            assert np.linalg.norm(centre - centres[frame, side].numpy()) < 5e-5  # metres: the centre follows
            assert abs(radius - float(radii[frame, side])) < 2e-4
    # The neutral face and every single expression at full weight stay within their allowance;
    # a blink squeezed further by squint, cheek and brow goes beyond it.
    expressions = len(model.expression_labels)
    neutral = model.neutral_params(expressions + 1)
    combined = torch.zeros(1, expressions)
    combined[0, [model.expression_labels.index(name) for name in
                 ("eyeBlinkLeft", "eyeSquintLeft", "cheekSquintLeft", "browDownLeft")]] = 1.0
    neutral = neutral.replace(expression=torch.cat([torch.eye(expressions), combined]),
                              body_shape=neutral.body_shape)
    with torch.no_grad():
        output = model(neutral, landmark_sets=[contact.eyeballs, contact.eyelids])
    excess = contact.penetration(output.landmarks["eyeballs"], output.landmarks["eyelids"]) - torch.as_tensor(
        contact.allowance, dtype=torch.float32)
    assert excess[:-1].max() < 1e-5 and excess[-1].max() > 2e-4
