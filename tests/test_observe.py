"""observe(): the detector pipeline, not-seen flags, cache and resume, bad inputs; σ model; CLI.

A fake detector keeps these tests fast and independent of MediaPipe; the MediaPipe backend is
tested on a few demo frames in test_observe_mediapipe.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from holocap.io import InputError
from holocap.observe import (LandmarkDetector, Observations, SigmaModel, Tracker,
                             calibration_report, fit_sigma_model, observe)


class BrightSpotDetector(LandmarkDetector):
    """Finds the brightest pixel as 'body' landmark 0 and its mirror as landmark 1; nothing in dark frames."""

    name = "bright_spot"
    version = "1"
    landmark_sets = [("spot_body", 2), ("spot_face", 1)]
    world_pose_labels = ["spot"]

    def __init__(self, fail_on: set[int] | None = None, interrupt_after: int | None = None) -> None:
        self.fail_on = fail_on or set()
        self.interrupt_after = interrupt_after
        self.calls = 0

    def open_track(self, video: bool = True) -> Tracker:
        return _SpotTracker(self)


class _SpotTracker(Tracker):
    def __init__(self, detector):
        self.detector = detector

    def __call__(self, image):
        detector = self.detector
        detector.calls += 1
        if detector.interrupt_after is not None and detector.calls > detector.interrupt_after:
            raise KeyboardInterrupt
        if detector.calls in detector.fail_on:
            raise RuntimeError("backend hiccup")
        out = detector.empty()
        grey = image.mean(axis=2)
        if grey.max() < 50:
            return out
        y, x = np.unravel_index(np.argmax(grey), grey.shape)
        out.mean[0] = (x, y)
        out.mean[1] = (image.shape[1] - 1 - x, y)
        out.confidence[:2] = 0.9
        out.visible[:2] = True
        out.region_scale[0] = 100.0
        out.world[0] = (0.0, 0.0, 1.0)
        return out


def write_video(path, frames=12, size=(64, 48), dark=()):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, size)
    for i in range(frames):
        image = np.zeros((size[1], size[0], 3), np.uint8)
        if i not in dark:
            cv2.circle(image, (5 + (3 * i) % 50, 20), 3, (255, 255, 255), -1)
        writer.write(image)
    writer.release()
    return path


def test_observe_gives_observations_with_not_seen_frames(tmp_path):
    video = write_video(tmp_path / "cam.avi", dark={3, 4})
    observations, report = observe([video], BrightSpotDetector(), cache=False)
    assert observations.shape == (12, 1, 3)
    assert observations.camera_names == ["cam"]
    assert observations.landmark_sets == [("spot_body", 2), ("spot_face", 1)]
    seen = observations.visible[:, 0, 0]
    assert not seen[3] and not seen[4] and seen[[0, 1, 2, 5]].all()
    assert not observations.visible[:, 0, 2].any()          # the face region is never seen
    np.testing.assert_allclose(observations.mean[0, 0, 0], (5, 20), atol=1.5)
    assert (observations.sigma[observations.visible] > 0).all()
    assert observations.world_pose.shape == (12, 1, 1, 3)
    np.testing.assert_allclose(observations.timestamps[:, 0], np.arange(12) / 30.0, atol=1e-3)
    assert report.cameras[0].frames_with_body == 10


def test_detector_failures_become_not_seen_frames(tmp_path):
    video = write_video(tmp_path / "cam.avi")
    observations, report = observe([video], BrightSpotDetector(fail_on={2}), cache=False)
    assert not observations.visible[1, 0].any() and observations.visible[0, 0, 0]
    assert report.cameras[0].detector_failures == 1
    assert "backend hiccup" in report.cameras[0].problems[0]


def test_cache_skips_detection_and_an_interrupted_run_resumes(tmp_path):
    video = write_video(tmp_path / "cam.avi", frames=50)
    interrupted = BrightSpotDetector(interrupt_after=30)
    with pytest.raises(KeyboardInterrupt):
        observe([video], interrupted, cache_dir=tmp_path / "cache")
    resumed = BrightSpotDetector()
    observations, report = observe([video], resumed, cache_dir=tmp_path / "cache")
    assert resumed.calls == 20 and report.cameras[0].frames_from_cache == 30   # nothing lost, nothing redone
    fresh, _ = observe([video], BrightSpotDetector(), cache=False)
    np.testing.assert_array_equal(observations.visible, fresh.visible)
    np.testing.assert_allclose(observations.mean[fresh.visible], fresh.mean[fresh.visible])
    again = BrightSpotDetector()
    observe([video], again, cache_dir=tmp_path / "cache")
    assert again.calls == 0
    # A chunk that no longer reads (damaged, or written by an older holocap) is detected again,
    # though the camera was complete: its frames are not silently lost.
    chunk = sorted((tmp_path / "cache").rglob("chunk_*.npz"))[1]
    chunk.write_bytes(b"not an npz")
    repaired = BrightSpotDetector()
    recovered, _ = observe([video], repaired, cache_dir=tmp_path / "cache")
    assert repaired.calls == 50 - 20 and recovered.visible.sum() == observations.visible.sum()
    # A copy of the same content hits the same cache; another range does not.
    (tmp_path / "copy.avi").write_bytes(video.read_bytes())
    copy = BrightSpotDetector()
    observe([tmp_path / "copy.avi"], copy, cache_dir=tmp_path / "cache")
    assert copy.calls == 0
    ranged = BrightSpotDetector()
    observe([video], ranged, stride=5, cache_dir=tmp_path / "cache")
    assert ranged.calls == 10


def test_cameras_in_parallel_match_one_at_a_time_and_an_interrupt_keeps_every_camera(tmp_path):
    videos = [write_video(tmp_path / f"cam{c}.avi", frames=40 + 5 * c, dark={c + 2}) for c in range(3)]
    serial, _ = observe(videos, BrightSpotDetector(), cache=False, workers=1)
    parallel, report = observe(videos, BrightSpotDetector(), cache=False, workers=2)
    np.testing.assert_array_equal(parallel.visible, serial.visible)
    np.testing.assert_array_equal(parallel.mean[serial.visible], serial.mean[serial.visible])
    assert report.frames_detected == 40 + 45 + 50
    # Interrupted while two cameras run at once: what both had detected is cached, the rest resumes.
    with pytest.raises(KeyboardInterrupt):
        observe(videos, BrightSpotDetector(interrupt_after=50), cache_dir=tmp_path / "cache", workers=2)
    resumed = BrightSpotDetector()
    observations, report = observe(videos, resumed, cache_dir=tmp_path / "cache", workers=2)
    cached = [camera.frames_from_cache for camera in report.cameras]
    assert sum(cached) >= 49 and cached[0] > 0 and cached[1] > 0      # both running cameras kept their frames
    assert resumed.calls == 135 - sum(cached)                         # nothing redone
    np.testing.assert_array_equal(observations.visible, serial.visible)


def test_bad_inputs_raise_clear_errors_before_any_work(tmp_path):
    good = write_video(tmp_path / "good.avi")
    (tmp_path / "empty.mp4").write_bytes(b"")
    (tmp_path / "junk.mp4").write_bytes(b"not a video at all" * 100)
    write_video(tmp_path / "zero.avi", frames=0)            # a valid container with no frame
    for bad, message in ((tmp_path / "zero.avi", "no decodable frames"), (tmp_path / "missing.mp4", "does not exist"), (tmp_path / "empty.mp4", "empty file"),
                         (tmp_path / "junk.mp4", "cannot open it as a video")):
        detector = BrightSpotDetector()
        with pytest.raises(InputError, match=message):
            observe([good, bad], detector, cache=False)
        assert detector.calls == 0


def test_truncated_video_keeps_decoded_frames_and_flags_the_rest(tmp_path):
    video = write_video(tmp_path / "cam.avi", frames=40)
    data = video.read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    other = write_video(tmp_path / "other.avi", frames=40)
    observations, report = observe([tmp_path / "cut.avi", other], BrightSpotDetector(), cache_dir=tmp_path / "c")
    cut = report.cameras[0]
    assert 0 < cut.frames_decoded < 40 and any("ended after" in p for p in cut.problems)
    assert observations.visible[: cut.frames_decoded - 1, 0, 0].all()
    assert not observations.visible[cut.frames_decoded:, 0].any()
    assert observations.visible[:, 1, 0].all()
    again = BrightSpotDetector()                   # a truncated file is not retried on every run
    _, report2 = observe([tmp_path / "cut.avi"], again, cache_dir=tmp_path / "c")
    assert again.calls == 0 and report2.cameras[0].problems


def test_image_folder_and_duplicate_names(tmp_path):
    for folder in ("a/cam", "b/cam"):
        (tmp_path / folder).mkdir(parents=True)
        for i in range(3):
            image = np.zeros((30, 40, 3), np.uint8)
            image[10, 5 + i] = 255
            cv2.imwrite(str(tmp_path / folder / f"f{i}.png"), image)
    observations, _ = observe([tmp_path / "a/cam", tmp_path / "b/cam"], BrightSpotDetector(), cache=False)
    assert observations.camera_names == ["cam", "cam_2"]
    np.testing.assert_allclose(observations.mean[2, 1, 0], (7, 10))


def test_sigma_model_fit_is_calibrated_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    sets = [("a", 5), ("b", 3)]
    truth = SigmaModel(sets, np.log(rng.uniform(0.005, 0.05, 8)), np.array([2.0, 0.5]))
    samples = 4000
    confidence = rng.uniform(0.2, 1.0, (samples, 8))
    scale = rng.uniform(50, 500, (samples, 2))
    sigma = truth(confidence, scale)
    error = rng.normal(size=(samples, 8, 2)) * sigma[..., None]
    mask = rng.random((samples, 8)) > 0.1
    fitted = fit_sigma_model(sets, confidence, scale, error, mask, source="test")
    np.testing.assert_allclose(fitted.slope, truth.slope, atol=0.15)
    np.testing.assert_allclose(fitted.log_scale, truth.log_scale, atol=0.1)
    report = calibration_report(fitted, confidence, scale, error, mask)
    for name in ("a", "b"):
        assert 0.95 < report[name]["rms_normalised"] < 1.05
    fitted.save(tmp_path / "s.npz")
    loaded = SigmaModel.load(tmp_path / "s.npz")
    np.testing.assert_allclose(loaded(confidence, scale), fitted(confidence, scale))
    assert loaded.source == "test"


def test_spread_gain_is_recovered_and_grows_sigma_where_two_readings_disagree(tmp_path):
    from holocap.observe import fit_spread_gain

    rng = np.random.default_rng(1)
    sets = [("a", 4), ("b", 2)]
    base = SigmaModel(sets, np.log(np.full(6, 0.01)), np.zeros(2))
    truth = SigmaModel(sets, base.log_scale, base.slope, spread_gain=np.array([0.8, 2.0]))
    samples = 6000
    confidence = np.ones((samples, 6))
    scale = np.full((samples, 2), 300.0)          # base σ = 3 px
    # Most readings agree to within a pixel; a few fall far apart, and err as much.
    spread = np.where(rng.random((samples, 6)) < 0.05, rng.uniform(20, 80, (samples, 6)), rng.uniform(0, 1, (samples, 6)))
    spread[rng.random((samples, 6)) < 0.1] = np.nan   # one reading only: base σ
    sigma = truth(confidence, scale, spread)
    assert np.allclose(sigma[np.isnan(spread)], 3.0) and (sigma[spread > 20] > 15).all()
    error = rng.normal(size=(samples, 6, 2)) * sigma[..., None]
    fitted = fit_spread_gain(base, confidence, scale, spread, error, np.ones((samples, 6), bool))
    np.testing.assert_allclose(fitted.spread_gain, truth.spread_gain, rtol=0.1)
    np.testing.assert_allclose(fitted.log_scale, base.log_scale, atol=0.05)
    # σ without the spread would be far too small where the readings disagree.
    far = spread > 20
    naive = (error[far] / base(confidence, scale)[far][:, None]) ** 2
    assert np.sqrt(naive.mean()) > 4
    report = calibration_report(fitted, confidence, scale, error, np.ones((samples, 6), bool), spread)
    assert all(0.95 < report[name]["rms_normalised"] < 1.05 for name in ("a", "b"))
    fitted.save(tmp_path / "s.npz")
    np.testing.assert_allclose(SigmaModel.load(tmp_path / "s.npz").spread_gain, fitted.spread_gain)


def test_cli_observe_writes_observations_and_reports_bad_input(tmp_path, monkeypatch):
    from holocap.cli import app

    runner = CliRunner()
    missing = runner.invoke(app, ["observe", str(tmp_path / "nope.mp4"), "-o", str(tmp_path / "o.npz")])
    assert missing.exit_code == 1 and "does not exist" in missing.output and "Traceback" not in missing.output
    # The real backend on a dark video: every frame is "not seen", nothing crashes.
    video = write_video(tmp_path / "dark.avi", frames=3, size=(96, 64), dark={0, 1, 2})
    monkeypatch.setenv("HOLOCAP_CACHE_DIR", str(tmp_path / "cache"))
    result = runner.invoke(app, ["observe", str(video), "-o", str(tmp_path / "o.npz")])
    assert result.exit_code == 0, result.output
    assert "no person was seen" in result.output
    observations = Observations.load(tmp_path / "o.npz")
    assert observations.shape == (3, 1, 553) and not observations.visible.any()
    # One camera is read mirrored too unless told otherwise; several are not.
    assert "mirror_average" in observations.detector
    single = runner.invoke(app, ["observe", str(video), "-o", str(tmp_path / "s.npz"), "--single-reading"])
    assert single.exit_code == 0, single.output
    assert "mirror_average" not in Observations.load(tmp_path / "s.npz").detector
    two = runner.invoke(app, ["observe", str(video), str(video), "-o", str(tmp_path / "t.npz")])
    assert two.exit_code == 0, two.output
    assert "mirror_average" not in Observations.load(tmp_path / "t.npz").detector


def test_packaged_sigma_model_matches_the_mediapipe_backend():
    from holocap.observe import MediaPipeHolistic, packaged_sigma_model

    detector = MediaPipeHolistic()
    model = packaged_sigma_model(detector.sigma_name, detector.landmark_sets)
    assert model.landmark_sets == detector.landmark_sets and "synthetic renders" in model.source
    sigma = model(np.full((1, detector.num_landmarks), 0.9), np.array([[1200.0, 200.0, 80.0, 80.0]]))
    assert np.isfinite(sigma).all() and (sigma > 0).all()
    # Without a shipped file the backend-agnostic guess is used.
    assert packaged_sigma_model("nothing", [("x", 2)]).source.startswith("uncalibrated")


def test_world_pose_round_trips_and_old_files_without_it_still_load(tmp_path):
    from holocap.observe import ObservationsError

    rng = np.random.default_rng(3)
    common = dict(camera_names=["a"], landmark_sets=[("s", 2)], mean=rng.uniform(0, 9, (4, 1, 2, 2)),
                  sigma=np.ones((4, 1, 2)), visible=np.ones((4, 1, 2), bool), timestamps=np.zeros((4, 1)))
    with_world = Observations(**common, world_pose=rng.normal(size=(4, 1, 3, 3)), world_pose_labels=["x", "y", "z"])
    with_world.save(tmp_path / "w.npz")
    loaded = Observations.load(tmp_path / "w.npz")
    np.testing.assert_allclose(loaded.world_pose, with_world.world_pose)
    assert loaded.world_pose_labels == ["x", "y", "z"]
    Observations(**common).save(tmp_path / "old.npz")       # the v1 layout without the optional keys
    assert "world_pose" not in np.load(tmp_path / "old.npz").files
    assert Observations.load(tmp_path / "old.npz").world_pose is None
    with pytest.raises(ObservationsError, match="world_pose"):
        Observations(**common, world_pose=np.zeros((3, 1, 3, 3)), world_pose_labels=["x", "y", "z"])
