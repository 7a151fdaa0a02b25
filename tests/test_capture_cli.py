"""`holocap capture` end to end on the embedded sample (a few frames), and its bad-input messages."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from holocap.cli import app, embedded_sample_videos
from holocap.fit.capture import Capture


def test_capture_of_the_embedded_sample_writes_the_capture_folder(tmp_path, monkeypatch):
    videos = embedded_sample_videos()
    assert [video.name for video in videos] == ["cam01.mp4", "cam02.mp4", "cam03.mp4", "cam04.mp4"]
    out = tmp_path / "capture"
    result = CliRunner().invoke(app, ["capture", str(videos[0]), str(videos[1]), "--stop", "6",
                                      "--iterations", "3", "-o", str(out)])
    assert result.exit_code == 0, result.output
    capture = Capture.load(out)
    assert capture.params.num_frames == 6 and capture.cameras.names == ["cam01", "cam02"]
    summary = json.loads((out / "summary.json").read_text())
    stages = {"observe", "initialise", "calibrate", "place on triangulation", "body", "refine", "world", "total"}
    # Two views: placed on the triangulated body (no placement stage); the self-calibrated rig is kept in stage 3.
    assert set(summary["timings_s"]) >= stages and "placement" not in summary["timings_s"]
    # Every frame is also read mirrored by default, whatever the number of cameras, and the summary
    # says which detector it was.
    assert summary["detector"].startswith("mediapipe_holistic/") and "mirror_average" in summary["detector"]
    assert (out / "observations.npz").exists() and (out / "cameras.json").exists()
    assert (out / "export" / "capture.glb").stat().st_size > 1_000_000  # the animated, skinned mesh
    # A re-run of the same command reuses the finished fit; other options fit again.
    import holocap.fit.capture as capture_module

    def refit(*args, **kwargs):
        raise AssertionError("fitted again")

    monkeypatch.setattr(capture_module, "fit_observations", refit)
    command = ["capture", str(videos[0]), str(videos[1]), "--stop", "6", "-o", str(out)]
    again = CliRunner().invoke(app, [*command, "--iterations", "3"])
    assert again.exit_code == 0, again.output
    assert Capture.load(out).params.body_pose.equal(capture.params.body_pose)
    changed = CliRunner().invoke(app, [*command, "--iterations", "4"])
    assert isinstance(changed.exception, AssertionError) and "fitted again" in str(changed.exception)


def test_capture_of_a_missing_file_says_which(tmp_path):
    result = CliRunner().invoke(app, ["capture", str(tmp_path / "nothere.mp4"), "-o", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "nothere.mp4" in result.output and "Traceback" not in result.output


def test_capture_with_a_known_calibration_keeps_it_and_refuses_a_bad_file(tmp_path):
    from importlib import resources

    import numpy as np
    import roma

    from holocap.camera import load_qualisys_calibration

    videos = embedded_sample_videos()[:2]
    calibration = Path(str(resources.files("holocap") / "data" / "samples" / "pose2sim_demo" / "Calib.qca.txt"))
    out = tmp_path / "calibrated"
    result = CliRunner().invoke(app, ["capture", *map(str, videos), "--stop", "4", "--iterations", "2",
                                      "--calibration", str(calibration), "-o", str(out)])
    assert result.exit_code == 0, result.output
    capture, known = Capture.load(out), load_qualisys_calibration(calibration).select(["cam01", "cam02"])
    # Moved into the capture's world (y up, floor at 0), the two cameras keep the calibration's relative pose.
    relative = capture.cameras.R[1].double() @ capture.cameras.R[0].double().T
    assert float(roma.rotmat_geodesic_distance(relative, known.R[1] @ known.R[0].T)) < 1e-4
    np.testing.assert_allclose(capture.cameras.K.double().numpy(), known.K.numpy(), rtol=1e-5)
    bad = tmp_path / "rig.yaml"
    bad.write_text("cameras: []\n")
    refused = CliRunner().invoke(app, ["capture", *map(str, videos), "--calibration", str(bad), "-o", str(out)])
    assert refused.exit_code == 1 and "rig.yaml" in refused.output and "Traceback" not in refused.output


def test_capture_refuses_fields_of_view_that_do_not_fit_the_inputs(tmp_path):
    videos = embedded_sample_videos()[:2]
    unreadable = CliRunner().invoke(app, ["capture", *map(str, videos), "--fov", "wide", "-o", str(tmp_path / "a")])
    assert unreadable.exit_code == 2 and "expected degrees" in unreadable.output
    miscounted = CliRunner().invoke(app, ["capture", *map(str, videos), "--stop", "4", "--fov", "65,40,40",
                                          "-o", str(tmp_path / "b")])
    assert miscounted.exit_code == 1, miscounted.output
    assert "one per view (2), got 3" in miscounted.output and "Traceback" not in miscounted.output
