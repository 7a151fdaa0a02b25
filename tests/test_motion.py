"""BVH reading, CMU → HumanModel retargeting, the pose library and its trial split."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from conftest import shared_path
from holocap.model.motion import (CMU_TO_MAKEHUMAN, MotionFileError, deepmimic_motion_dir, load_pose_library,
                                  minimal_rotation, read_bvh, read_deepmimic, read_motion, retarget_bvh,
                                  split_by_trial, trial_id)

SAMPLES = ("data", "cmu_bvh_samples")
# A walk, arms held out sideways, and a deep forward bend: together they turn every limb bone.
RETARGET_FILES = ("07_01.bvh", "143_36.bvh", "144_30.bvh")
CMU_JOINTS_WITH_CHANNELS = 31


def sample(name: str):
    return shared_path(*SAMPLES, name)


def angles_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cosine = np.einsum("...d,...d->...", a, b) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def test_reader_parses_a_cmu_file():
    path = sample("01_02.bvh")
    motion = read_bvh(path)
    assert motion.num_frames == 15
    assert sum(bool(order) for order in motion.rotation_orders) == CMU_JOINTS_WITH_CHANNELS
    assert motion.joint_names[0] == "Hips" and motion.parents[0] == -1
    assert set(motion.rotation_orders) == {"ZYX", ""}  # End Sites have no channels
    assert motion.frame_time == pytest.approx(1 / 120, rel=1e-3)
    first_frame = [float(v) for v in path.read_text().split("Frame Time:")[1].split("\n")[1].split()]
    np.testing.assert_allclose(motion.root_translation[0], first_frame[:3])
    np.testing.assert_allclose(motion.euler_degrees[0, 0], first_frame[3:6])  # Hips: Z, Y, X
    np.testing.assert_allclose(motion.euler_degrees[0, 1], first_frame[6:9])  # LHipJoint
    # The rest pose is the offsets summed down the chain: the knee is below the hip.
    rest = motion.rest_positions()
    np.testing.assert_allclose(rest[motion.index("LeftLeg")],
                               motion.offsets[[0, 1, 2, 3]].sum(axis=0))
    assert rest[motion.index("LeftFoot"), 1] < rest[motion.index("LeftLeg"), 1] < rest[motion.index("LeftUpLeg"), 1]


def test_continuous_windows_split_the_samples_at_their_cuts():
    # The samples hold three windows each, far apart in their takes (the data's README).
    assert read_bvh(sample("02_06.bvh")).continuous_windows() == [(0, 5), (5, 10), (10, 15)]
    assert read_bvh(sample("07_01_b.bvh")).continuous_windows() == [(0, 7), (7, 14), (14, 21)]
    # A file without cuts is one window.
    motion = read_bvh(sample("02_06.bvh"))
    first = motion.continuous_windows()[0]
    motion.euler_degrees, motion.root_translation = (motion.euler_degrees[slice(*first)],
                                                     motion.root_translation[slice(*first)])
    assert motion.continuous_windows() == [(0, 5)]


HEADER = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0 2 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 2 0
    }
  }
}
"""


@pytest.mark.parametrize("text, problem", [
    (HEADER, "no MOTION section"),
    (HEADER + "MOTION\nFrames: 2\nFrame Time: 0.01\n" + "0 " * 9 + "\n" + "0 " * 8 + "\n",
     "line 20: 8 values, the HIERARCHY declares 9 channels"),
    (HEADER.replace("Yrotation Xrotation\n    End", "Yrotation Wrotation\n    End")
     + "MOTION\nFrames: 1\nFrame Time: 0.01\n" + "0 " * 9 + "\n", "unknown channel 'Wrotation' on joint Spine"),
    (HEADER + "MOTION\nFrames: 3\nFrame Time: 0.01\n" + "0 " * 9 + "\n", "'Frames: 3' but 1 frame lines follow"),
])
def test_malformed_files_raise_naming_the_file(tmp_path, text, problem):
    path = tmp_path / "broken.bvh"
    path.write_text(text)
    with pytest.raises(MotionFileError) as raised:
        read_bvh(path)
    assert str(path) in str(raised.value) and problem in str(raised.value)


def test_small_file_reads_with_end_sites(tmp_path):
    path = tmp_path / "small.bvh"
    path.write_text(HEADER + "MOTION\nFrames: 1\nFrame Time: 0.01\n1 2 3 90 0 0 0 0 0\n")
    motion = read_bvh(path)
    assert motion.joint_names == ["Hips", "Spine", "Spine_end"]
    _, positions = motion.forward_kinematics()
    # Hips turned 90° about z: the spine, 2 up in rest, points along -x.
    np.testing.assert_allclose(positions[0], [[1, 2, 3], [-1, 2, 3], [-3, 2, 3]], atol=1e-12)


def test_minimal_rotation_takes_source_to_target():
    generator = np.random.default_rng(0)
    source = generator.normal(size=(50, 3))
    target = np.concatenate([generator.normal(size=(48, 3)), -source[48:49], source[49:50]])
    rotations = minimal_rotation(source, target)
    turned = np.einsum("nij,nj->ni", rotations, source)
    assert angles_degrees(turned, target).max() < 1e-5
    # Minimal: the axis is perpendicular to both vectors, so the angle turned equals the angle between them.
    turned_angle = np.degrees(np.arccos(np.clip((np.trace(rotations, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(turned_angle, angles_degrees(source, target), atol=1e-6)


def model_and_source_directions(model, motion, params):
    """(F, B) angle in degrees between each mapped limb bone of the posed model and of the source."""
    joints = model(params, vertices=False).joints.double().numpy()
    _, source = motion.forward_kinematics()
    labels = model.bone_labels
    errors = []
    for mapping in CMU_TO_MAKEHUMAN:
        if not mapping.limb:
            continue
        model_direction = joints[:, labels.index(mapping.target_end)] - joints[:, labels.index(mapping.target)]
        source_direction = (source[:, motion.index(mapping.source_end)]
                            - source[:, motion.index(mapping.source_start)])
        errors.append(angles_degrees(model_direction, source_direction))
    return np.stack(errors, axis=1)


@pytest.mark.parametrize("name", RETARGET_FILES)
def test_retargeting_reproduces_source_bone_directions(model, name):
    motion = read_bvh(sample(name))
    params = retarget_bvh(model, motion)
    model.validate(params)
    assert params.num_frames == motion.num_frames
    errors = model_and_source_directions(model, motion, params)
    assert errors.shape[1] == 10  # thigh, shin, foot, upper arm and forearm of each side
    assert errors.mean() < 0.5 and errors.max() < 2.0, errors.max(axis=0)


def test_walking_body_is_upright_and_faces_where_it_walks(model):
    motion = read_bvh(sample("07_01.bvh"))
    params = retarget_bvh(model, motion)
    joints = model(params, vertices=False).joints.double().numpy()
    labels = model.bone_labels
    head, neck, root = (joints[:, labels.index(b)] for b in ("head", "neck01", "root"))
    feet = joints[:, [labels.index("foot.L"), labels.index("foot.R")]]
    assert (head[:, 1] - feet[..., 1].max(axis=1) > 1.2).all()  # metres: the root translation is scaled
    assert (feet[..., 1].min(axis=1) > -0.05).all() and (feet[..., 1].min(axis=1) < 0.2).all()  # on the floor
    assert angles_degrees(neck - root, np.array([0.0, 1.0, 0.0])).max() < 20.0
    # Facing direction (left × up) against the direction walked inside the first 5-frame window.
    left = joints[:, labels.index("upperleg01.L")] - joints[:, labels.index("upperleg01.R")]
    facing = np.cross(left, [0.0, 1.0, 0.0])
    walked = params.transl[4].double().numpy() - params.transl[0].double().numpy()
    walked[1] = 0.0
    assert angles_degrees(facing[0], walked) < 45.0


def test_mirrored_params_mirror_the_skeleton(model):
    motion = read_bvh(sample("143_36.bvh"))
    params = retarget_bvh(model, motion).frames(slice(0, 3))
    joints = model(params, vertices=False).joints
    mirrored = model(model.mirror(params), vertices=False).joints
    labels = model.bone_labels
    # Body joints only, the tongue's rest being asymmetric; 1 mm, as the rest neck02/03 sit 0.3 mm off the midline.
    body = [labels.index(label) for label in model.body_joint_labels]
    swap = [labels.index(label[:-2] + {".L": ".R", ".R": ".L"}[label[-2:]]) if label[-2:] in (".L", ".R")
            else labels.index(label) for label in model.body_joint_labels]
    reflected = joints[:, swap] * torch.tensor([-1.0, 1.0, 1.0], dtype=joints.dtype)
    torch.testing.assert_close(mirrored[:, body], reflected, atol=1e-3, rtol=0)


def test_pose_library_holds_mirrored_copies_and_trial_ids(model, tmp_path):
    for name in ("07_01.bvh", "07_01_b.bvh", "143_36.bvh"):
        shutil.copy(sample(name), tmp_path / name)
    library, trial_ids = load_pose_library(model, tmp_path)
    frames = sum(read_bvh(tmp_path / name).num_frames for name in ("07_01.bvh", "07_01_b.bvh", "143_36.bvh"))
    assert library.num_frames == len(trial_ids) == 2 * frames
    assert set(trial_ids) == {"07_01", "143_36"}
    model.validate(library)
    half = frames
    mirrored = model.mirror(library.frames(slice(0, half)))
    torch.testing.assert_close(library.body_pose[half:], mirrored.body_pose)
    assert trial_ids[half:] == trial_ids[:half]
    plain, plain_ids = load_pose_library(model, tmp_path, mirror=False)
    assert plain.num_frames == frames and plain_ids == trial_ids[:half]
    with pytest.raises(MotionFileError, match="no .bvh files"):
        load_pose_library(model, tmp_path / "empty")


def test_split_by_trial_keeps_every_trial_on_one_side():
    trial_ids = [trial_id(f"{subject:02d}_{take:02d}{suffix}.bvh")
                 for subject in range(1, 6) for take in range(1, 5) for suffix in ("", "_b") for _ in range(15)]
    assert trial_ids[15] == "01_01"
    train, held_out = split_by_trial(trial_ids, held_out_fraction=0.25, seed=3)
    assert len(train) + len(held_out) == len(trial_ids) and not set(train) & set(held_out)
    train_trials = {trial_ids[i] for i in train}
    held_out_trials = {trial_ids[i] for i in held_out}
    assert not train_trials & held_out_trials
    assert len(held_out_trials) == 5  # a quarter of 20 trials
    again = split_by_trial(trial_ids, held_out_fraction=0.25, seed=3)
    np.testing.assert_array_equal(again[1], held_out)
    with pytest.raises(ValueError, match="held_out_fraction"):
        split_by_trial(trial_ids, held_out_fraction=1.0)


def test_retargeting_onto_a_taller_body_scales_the_root(model):
    motion = read_bvh(sample("07_01.bvh"))
    tall = model.neutral_params(1)
    tall.body_shape[model.phenotype_labels.index("height")] = 1.0
    neutral_params, tall_params = retarget_bvh(model, motion), retarget_bvh(model, motion, body=tall)
    torch.testing.assert_close(tall_params.body_shape, tall.body_shape)
    assert model_and_source_directions(model, motion, tall_params).max() < 2.0
    # Longer legs: the root travels proportionally higher and further.
    assert (tall_params.transl[:, 1] > neutral_params.transl[:, 1] + 0.03).all()


# ------------------------------------------------------------------------- DeepMimic clips
def deepmimic_clip(name: str):
    return deepmimic_motion_dir() / f"humanoid3d_{name}.txt"


def test_deepmimic_walk_retargets_to_an_upright_body_walking_where_it_faces(model):
    motion = read_motion(deepmimic_clip("walk"))
    assert motion.num_frames == 39 and motion.frame_time == pytest.approx(1 / 30, rel=1e-3)
    assert motion.continuous_windows() == [(0, 39)]  # one continuous take, no cut
    params = retarget_bvh(model, motion)
    model.validate(params)
    # The directions of every mapped limb follow the clip's, as for CMU files.
    assert model_and_source_directions(model, motion, params).max() < 2.0
    joints = model(params, vertices=False).joints.double().numpy()
    labels = model.bone_labels
    head, neck, root = (joints[:, labels.index(b)] for b in ("head", "neck01", "root"))
    feet = joints[:, [labels.index("foot.L"), labels.index("foot.R")]]
    assert (head[:, 1] - feet[..., 1].max(axis=1) > 1.2).all()
    assert angles_degrees(neck - root, np.array([0.0, 1.0, 0.0])).max() < 25.0
    # Walking forwards: the body covers more than a metre along the way it faces (left × up), and
    # its left leg is on its left, so the humanoid's axes (facing +x, right +z) were turned right.
    left = joints[:, labels.index("upperleg01.L")] - joints[:, labels.index("upperleg01.R")]
    facing = np.cross(left, [0.0, 1.0, 0.0])
    facing /= np.linalg.norm(facing, axis=-1, keepdims=True)
    walked = params.transl[-1].double().numpy() - params.transl[0].double().numpy()
    assert float(facing.mean(axis=0) @ walked) > 1.0
    # The feet take turns in front: each is ahead of the other for part of the stride.
    ahead = np.einsum("fd,fd->f", feet[:, 0] - feet[:, 1], facing)
    assert ahead.max() > 0.2 and ahead.min() < -0.2
    # Knees bend forwards, never backwards (the revolute angle's sign).
    for side in ("L", "R"):
        hip, knee, ankle = (joints[:, labels.index(f"{bone}.{side}")] for bone in ("upperleg01", "lowerleg01", "foot"))
        assert (np.einsum("fd,fd->f", knee - (hip + ankle) / 2, facing) > -0.01).all()


@pytest.mark.parametrize("clip", ["run", "jump", "kick", "punch", "dance_a", "dance_b", "spin", "spinkick"])
def test_every_upright_deepmimic_clip_reads_as_one_continuous_take(clip):
    motion = read_deepmimic(deepmimic_clip(clip))
    _, positions = motion.forward_kinematics()
    assert motion.continuous_windows() == [(0, motion.num_frames)]
    assert 1 / motion.frame_time in (pytest.approx(24, abs=0.1), pytest.approx(30, abs=0.1), pytest.approx(60, abs=0.1))
    head_height = positions[:, motion.index("Head_end"), 1] - positions[:, motion.index("LeftFoot"), 1]
    assert np.median(head_height) > 1.2  # metres, on its feet


@pytest.mark.parametrize("text, problem", [
    ("not json", "cannot read the clip"),
    ('{"Loop": "wrap"}', "not a DeepMimic clip"),
    ('{"Frames": [[0.03, 1, 2]]}', "expected frames of 44 values"),
    ('{"Frames": [' + ", ".join(["[%g%s]" % (d, ", 0" * 43) for d in (0.03, 0.06, 0.03, 0.06, 0.0)]) + "]}",
     "frame durations are not one positive rate"),
    ('{"Frames": [' + ", ".join(["[0.03%s]" % (", 0" * 43)] * 3) + "]}", "a zero quaternion for the joint 'Hips'"),
    ('{"Frames": [[0.03, NaN' + ", 0" * 42 + "]]}", "frame 0 holds a value that is not a finite number"),
])
def test_malformed_deepmimic_clips_raise_naming_the_file(tmp_path, text, problem):
    path = tmp_path / "clip.txt"
    path.write_text(text)
    with pytest.raises(MotionFileError, match=problem) as error:
        read_motion(path)
    assert str(path) in str(error.value)


def test_unknown_motion_formats_are_refused(tmp_path):
    path = tmp_path / "clip.fbx"
    path.write_text("")
    with pytest.raises(MotionFileError, match="unknown motion format"):
        read_motion(path)
