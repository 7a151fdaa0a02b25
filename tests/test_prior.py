"""Priors: shipped weights, held-out likelihoods, energies' gradients, fallbacks, tiny training."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from conftest import shared_path
from holocap.prior import (JointLimitPrior, PosePrior, expression_energy, load_pose_prior, load_shape_prior)
from holocap.prior.pose import DEFAULT_JOINT_LIMITS, DEFAULT_POSE_PRIOR, PRIOR_DIR
from holocap.prior.shape import DEFAULT_SHAPE_PRIOR


@pytest.fixture(scope="module")
def prior(model):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shipped file must load without falling back
        loaded = load_pose_prior(model=model)
    assert isinstance(loaded, PosePrior)
    return loaded


@pytest.fixture(scope="module")
def library(model):
    from holocap.model.motion import load_pose_library, split_by_trial

    params, trials = load_pose_library(model, shared_path("data", "cmu_bvh_samples"))
    train, held_out = split_by_trial(trials, 0.2, seed=0)
    return params, torch.as_tensor(train), torch.as_tensor(held_out)


def test_shipped_files_are_small_and_load_with_weights_only():
    files = [DEFAULT_POSE_PRIOR, DEFAULT_JOINT_LIMITS, DEFAULT_SHAPE_PRIOR]
    for path in files:
        assert path.is_file(), f"{path.name} is not shipped"
        torch.load(path, weights_only=True)
    assert sum(p.stat().st_size for p in PRIOR_DIR.iterdir()) < 5e6


def test_representation_matches_model_forward_kinematics(model, generator):
    from holocap.model.sampling import random_params
    from holocap.prior.representation import body_features, body_skeleton

    params = random_params(model, 3, generator)
    params = model.neutral_params(3).replace(body_pose=params.body_pose)
    skeleton = body_skeleton(model)
    q = body_features(skeleton, params.global_orient, params.body_pose)
    joints = len(skeleton.modelled)
    positions = q[:, 6 * joints:6 * joints + 3 * joints].reshape(3, joints, 3)
    index = [model.bone_labels.index(skeleton.bones[s[0]]) for s in skeleton.segments]
    expected = model(params, vertices=False).joints[:, index]
    assert torch.allclose(positions, expected, atol=1e-5)


def test_heading_is_removed(prior, library):
    params, _, held_out = library
    pose = params.body_pose[held_out[:8]]
    orient = params.global_orient[held_out[:8]]
    turned = __import__("roma").rotvec_composition([torch.tensor([0.0, 1.3, 0.0]).expand(8, 3), orient])
    with torch.no_grad():
        assert torch.allclose(prior.body_log_prob(orient, pose), prior.body_log_prob(turned, pose), atol=1e-2)


def test_held_out_body_poses_beat_random_and_out_of_limit_poses(prior, library):
    params, train, held_out = library
    generator = torch.Generator().manual_seed(0)
    count = 256
    held = held_out[torch.randperm(len(held_out), generator=generator)[:count]]
    with torch.no_grad():
        held_lp = prior.body_log_prob(params.global_orient[held], params.body_pose[held])
        random = JointLimitPrior(prior.limits).sample_body(count, generator)
        random_lp = prior.body_log_prob(**random)
        pose = params.body_pose[train[:count]].clone()
        knee = prior.body_joint_labels.index("lowerleg01.L")
        pose[:, knee, 0] = prior.limits.body_low[knee, 0] - 0.3  # the knee bent forwards past its limit
        flipped_lp = prior.body_log_prob(params.global_orient[train[:count]], pose)
    assert held_lp.median() > random_lp.max()
    assert held_lp.median() > flipped_lp.median() + 50


def test_held_out_hands_beat_random_hands(prior, model):
    from holocap.prior.hands import sample_hand_poses

    hands = sample_hand_poses(model, 256, seed=7)
    with torch.no_grad():
        held = prior.hand_log_prob(hands)
        random = prior.hand_log_prob(JointLimitPrior(prior.limits).sample_hand(256, torch.Generator().manual_seed(0)))
        mirrored = prior.hand_log_prob(hands * torch.tensor([1.0, -1.0, -1.0]), right=True)
    assert held.median() > random.max()
    assert torch.allclose(held, mirrored, atol=1e-3)


def test_pose_energy_scores_each_hand_on_its_own(prior, model):
    # Both hands go through the flow in one batch; each frame's energy must still be its body's and its
    # own two hands' (the right mirrored), as separate evaluations give.
    from holocap.prior.hands import sample_hand_poses

    params = model.neutral_params(3).replace(left_hand_pose=sample_hand_poses(model, 3, seed=1),
                                             right_hand_pose=sample_hand_poses(model, 3, seed=2)
                                             * torch.tensor([1.0, -1.0, -1.0]))
    with torch.no_grad():
        energy = prior.energy(params)
        body = prior.energy(params, alpha_hand=0.0)
        hands = -prior.hand_log_prob(params.left_hand_pose) - prior.hand_log_prob(params.right_hand_pose, right=True)
    torch.testing.assert_close(energy, body + hands)
    assert hands.std() > 0  # the three frames' hands differ, so a mix-up between frames would show


def test_samples_are_valid_parameters(prior, model):
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        body = prior.sample_body(4, generator)
        hand = prior.sample_hand(4, generator)
    params = model.neutral_params(4).replace(left_hand_pose=hand, **body)
    model.validate(params)
    assert torch.isfinite(prior.energy(params)).all()


@pytest.mark.parametrize("kind", ["flow", "joint_limits"])
def test_pose_energy_has_finite_gradients(prior, model, kind):
    from holocap.model.sampling import random_params

    energy_prior = prior if kind == "flow" else JointLimitPrior(prior.limits)
    params = random_params(model, 6, torch.Generator().manual_seed(3), pose_std=1.5)
    pose = params.body_pose.clone()
    pose[0] = 0.0
    pose[1, :, 0] = torch.pi  # half turns everywhere
    params = params.replace(body_pose=pose).map(lambda t: t.detach().clone().requires_grad_(True))
    energy = energy_prior.energy(params, alpha_body=1.0, alpha_hand=1.0)
    assert energy.shape == (6,) and torch.isfinite(energy).all()
    energy.sum().backward()
    names = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose") if kind == "flow" else (
        "body_pose", "left_hand_pose", "right_hand_pose")  # joint limits do not depend on the root
    for name in names:
        assert torch.isfinite(getattr(params, name).grad).all(), name


def test_missing_or_corrupt_prior_falls_back_with_a_warning(tmp_path: Path):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file")
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": "something.else", "version": 1}, wrong)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(DEFAULT_POSE_PRIOR.read_bytes()[:10000])
    for path in (tmp_path / "missing.pt", corrupt, wrong, truncated):
        with pytest.warns(RuntimeWarning, match="falling back to the joint-limit prior"):
            fallback = load_pose_prior(path)
        assert isinstance(fallback, JointLimitPrior)


def test_joint_limit_prior_is_zero_inside_and_grows_outside(prior, model):
    simple = JointLimitPrior(prior.limits)
    params = model.neutral_params(2)
    pose = params.body_pose.clone()
    knee = model.body_joint_labels.index("lowerleg01.L")
    pose[1, knee, 0] = prior.limits.body_low[knee, 0] - 0.5
    energy = simple.energy(params.replace(body_pose=pose))
    assert energy[0] == 0 and energy[1] > 0


def test_tiny_training_run_decreases_the_loss(model):
    from holocap.prior.flow import FlowConfig, FlowDensity, train_flow
    from holocap.prior.hands import sample_hand_poses
    from holocap.prior.representation import hand_features, hand_skeleton

    skeleton = hand_skeleton(model)
    q = hand_features(skeleton, sample_hand_poses(model, 256, seed=0))
    density = FlowDensity(skeleton, FlowConfig(transforms=2, hidden=(32,)))
    history = train_flow(density, q, epochs=6, batch_size=64, lr=3e-3)
    assert history["train_nll"][-1] < history["train_nll"][0] - 10


def test_shape_prior(model):
    from anny.shape_distribution import SimpleShapeDistribution

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shape_prior = load_shape_prior()
    torch.manual_seed(0)
    _, sampled = SimpleShapeDistribution(model.anny).sample(500)
    population = torch.stack([sampled[label] for label in model.phenotype_labels], dim=1).float()
    uniform = torch.rand(500, 6)
    assert shape_prior.phenotype_log_prob(population).mean() > shape_prior.phenotype_log_prob(uniform).mean()
    params = model.neutral_params(1)
    low, high = model.param_range("body_shape")
    for body_shape in (low, high, params.body_shape, torch.full_like(low, 0.3)):
        values = params.replace(body_shape=body_shape.clone()).map(lambda t: t.detach().clone().requires_grad_(True))
        energy = shape_prior.energy(values)
        energy.backward()
        assert torch.isfinite(energy) and torch.isfinite(values.body_shape.grad).all()
        assert torch.isfinite(values.face_shape.grad).all()
    with pytest.warns(RuntimeWarning, match="shape prior unavailable"):
        assert torch.isfinite(load_shape_prior("missing.pt").energy(params))


def test_expression_energy():
    psi = torch.tensor([[0.0, 0.5, 1.0, -0.5, 1.5]], requires_grad=True)
    energy = expression_energy(psi)
    assert torch.allclose(energy, torch.tensor([0.0 + 0.5 + 1.0 + 0.5 + 0.5**4 + 1.5 + 0.5**4]))
    energy.sum().backward()
    assert torch.isfinite(psi.grad).all()


def test_energy_functions(model):
    from holocap.prior.energies import joint_limit_energy, pose_energy, shape_energy

    params = model.neutral_params(2, requires_grad=True)
    total = pose_energy(params).sum() + joint_limit_energy(params).sum() + shape_energy(params)
    total = total + expression_energy(params.expression).sum()
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(params.body_pose.grad).all()


def test_hand_library_is_anatomical(model):
    from holocap.prior.hands import DIP_COUPLING, gesture_poses, sample_hand_poses

    hands = sample_hand_poses(model, 500, seed=0)
    assert hands.shape == (500, 19, 3) and torch.isfinite(hands).all()
    labels = model.left_hand_joint_labels
    pip, dip = hands[:, labels.index("finger3-2.L")].norm(dim=1), hands[:, labels.index("finger3-3.L")].norm(dim=1)
    assert ((dip - DIP_COUPLING * pip).abs() < 0.25).float().mean() > 0.95  # tendon coupling
    assert hands.norm(dim=-1).max() < 1.7  # no joint beyond ~97 degrees
    fist, open_hand = gesture_poses(model, ["fist", "open"])
    assert fist.norm(dim=-1).sum() > 5 * open_hand.norm(dim=-1).sum()


def test_train_prior_command(tmp_path, model, monkeypatch):
    from typer.testing import CliRunner

    from holocap.cli import app

    monkeypatch.setattr("holocap.model.HumanModel", lambda: model)  # reuse the session's model

    data = shared_path("data", "cmu_bvh_samples")
    small = tmp_path / "bvh"
    small.mkdir()
    for path in sorted(data.glob("*.bvh"))[:4]:
        (small / path.name).write_bytes(path.read_bytes())
    output = tmp_path / "priors" / "pose.pt"
    result = CliRunner().invoke(app, ["train-prior", "--data", str(small), "-o", str(output), "--epochs-body", "1",
                                      "--epochs-hand", "1", "--hand-poses", "100"])
    assert result.exit_code == 0, result.output
    assert isinstance(load_pose_prior(output, model=model), PosePrior)
    assert (output.parent / "joint_limits.pt").is_file()
    bad = CliRunner().invoke(app, ["train-prior", "--data", str(tmp_path / "nothing"), "-o", str(output)])
    assert bad.exit_code != 0 and "Traceback" not in bad.output


def test_minimising_the_pose_energy_gives_likely_poses(prior, model):
    start = JointLimitPrior(prior.limits).sample_body(4, torch.Generator().manual_seed(1))
    body_pose = start["body_pose"].clone().requires_grad_(True)
    optimiser = torch.optim.LBFGS([body_pose], max_iter=60, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        energy = prior.energy(model.neutral_params(4).replace(body_pose=body_pose)).sum()
        energy.backward()
        return energy

    optimiser.step(closure)
    with torch.no_grad():
        before = prior.body_log_prob(start["global_orient"], start["body_pose"])
        after = prior.body_log_prob(start["global_orient"], body_pose)
    assert torch.isfinite(body_pose).all()
    assert (after > before + 500).all() and after.median() > 200
