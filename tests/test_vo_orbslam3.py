"""ORB-SLAM3 backend: loads a vocabulary trained by drivers/orb_vocabulary.py and tracks the
synthetic wall; a killed or hung worker gives LOST, is restarted and its poses re-anchored
in the same ``vo`` frame; bad arguments and files fail before the upstream library can
``exit()``; the settings file carries the rectified calibration."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

pytest.importorskip("pyorbslam3")

from test_vo_opencv import BASELINE, FX, HEIGHT, K_IDEAL, WIDTH, ate_m, synthetic_sequence, write_euroc

from drivers.orb_vocabulary import VocabularyError, extract_orb_descriptors, save_vocabulary, train_vocabulary
from drivers.stereo_types import StereoCalibration, TrackingState
from drivers.vo_orbslam3 import Orbslam3Error, Orbslam3VO, orbslam3_settings

SETTINGS = {"ORBextractor.nFeatures": 800}  # small images: fewer features than the 2000 at 672x376


@pytest.fixture(scope="module")
def sequence():
    return synthetic_sequence(60)


@pytest.fixture(scope="module")
def vocabulary(tmp_path_factory, sequence):
    # Trained on another wall than the one tracked, as a site vocabulary would be.
    images = [left for left, _r, _T in synthetic_sequence(6, seed=5)]
    desc, index = extract_orb_descriptors(images, n_features=600)
    path = tmp_path_factory.mktemp("voc") / "site_voc.txt"
    save_vocabulary(train_vocabulary(desc, index, k=8, levels=3), path)
    return path


def _vo(vocabulary, **kwargs) -> Orbslam3VO:
    return Orbslam3VO(K_IDEAL, BASELINE, WIDTH, HEIGHT, vocabulary, settings=SETTINGS, start_timeout_s=60.0, **kwargs)


def _truth_in_vo(sequence) -> np.ndarray:
    T_vo_world = np.linalg.inv(sequence[0][2])
    return np.array([(T_vo_world @ T)[:3, 3] for _l, _r, T in sequence])


def test_tracks_with_a_trained_vocabulary_and_cleans_up(vocabulary, sequence):
    vo = _vo(vocabulary)
    pid, tmpdir = vo.worker_pid, vo.settings_path.parent
    try:
        assert pid is not None and pid != os.getpid()
        results = [vo.track(left, right, i / 30.0) for i, (left, right, _T) in enumerate(sequence)]
    finally:
        vo.close()
    assert all(r.state == TrackingState.OK for r in results), [
        (i, r.detail) for i, r in enumerate(results) if r.state != TrackingState.OK
    ]
    np.testing.assert_allclose(results[0].T_vo_cam, np.eye(4), atol=1e-6)
    est = np.array([r.T_vo_cam[:3, 3] for r in results])
    assert ate_m(est, _truth_in_vo(sequence)) < 0.05
    assert np.abs(est - _truth_in_vo(sequence)).max() < 0.1  # no alignment: vo is the first camera
    assert all(r.quality > 50 for r in results)
    assert not tmpdir.exists()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_killed_worker_is_lost_then_restarted_and_reanchored(vocabulary, sequence):
    vo = _vo(vocabulary)
    try:
        results, pids = [], []
        for i, (left, right, _T) in enumerate(sequence):
            if i == 25:
                os.kill(vo.worker_pid, signal.SIGKILL)
            pids.append(vo.worker_pid)
            r = vo.track(left, right, i / 30.0)
            results.append(r)
            if r.state == TrackingState.LOST:
                assert vo.wait_until_ready(60.0), vo._failure_reason
    finally:
        vo.close()
    assert [r.state for r in results[:25]] == [TrackingState.OK] * 25
    assert results[25].state == TrackingState.LOST and results[25].T_vo_cam is None
    assert "killed by SIGKILL" in results[25].detail and str(pids[25]) in results[25].detail
    assert vo.restarts == 1 and pids[26] != pids[25]
    assert all(r.state == TrackingState.OK for r in results[26:])
    # Re-anchored: the first pose of the new worker is the last good one (frame 24), and the
    # rest follows in the same vo frame, off by the motion of the two untracked frames.
    np.testing.assert_allclose(results[26].T_vo_cam, results[24].T_vo_cam, atol=1e-6)
    truth = _truth_in_vo(sequence)
    gap = np.linalg.norm(truth[26] - truth[24])
    est = np.array([r.T_vo_cam[:3, 3] for r in results[26:]])
    assert np.abs(est - truth[26:]).max() < gap + 0.1
    assert np.linalg.norm(est[0] - truth[26]) > 0.5 * gap  # the gap shows as drift, as documented


def test_hung_worker_times_out_and_is_replaced(vocabulary, sequence):
    vo = _vo(vocabulary, frame_timeout_s=1.0)
    try:
        for i in range(5):
            assert vo.track(*sequence[i][:2], i / 30.0).state == TrackingState.OK
        hung = vo.worker_pid
        os.kill(hung, signal.SIGSTOP)
        r = vo.track(*sequence[5][:2], 5 / 30.0)
        assert r.state == TrackingState.LOST and "did not answer within frame_timeout_s=1 s" in r.detail
        with pytest.raises(ProcessLookupError):
            os.kill(hung, 0)  # the watchdog killed it
        assert vo.wait_until_ready(60.0) and vo.worker_pid != hung
        r = vo.track(*sequence[6][:2], 6 / 30.0)
        assert r.state == TrackingState.OK
    finally:
        vo.close()


def test_reset_starts_a_new_vo_frame(vocabulary, sequence):
    vo = _vo(vocabulary)
    try:
        for i in range(10):
            r = vo.track(*sequence[i][:2], i / 30.0)
        assert np.linalg.norm(r.T_vo_cam[:3, 3]) > 0.05
        vo.reset()
        for i in range(10, 14):
            r = vo.track(*sequence[i][:2], i / 30.0)
            if r.state == TrackingState.OK:
                break
        np.testing.assert_allclose(r.T_vo_cam, np.eye(4), atol=1e-6)
    finally:
        vo.close()


def _temp_dirs() -> set[str]:
    import glob
    import tempfile

    return set(glob.glob(os.path.join(tempfile.gettempdir(), "hdlr-orbslam3-*")))


def test_bad_arguments_and_files_fail_clearly(vocabulary, tmp_path):
    before = _temp_dirs()
    with pytest.raises(FileNotFoundError, match="ORB vocabulary not found"):
        Orbslam3VO(K_IDEAL, BASELINE, WIDTH, HEIGHT, tmp_path / "none.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("this is not a vocabulary\n")
    with pytest.raises(VocabularyError, match="not a DBoW2 text vocabulary"):
        Orbslam3VO(K_IDEAL, BASELINE, WIDTH, HEIGHT, bad)
    # A body DBoW2's loader would loop on forever (unparsable token): refused before any worker starts.
    bad.write_text(vocabulary.read_text().replace("\n0 ", "\n0 zz ", 1))
    with pytest.raises(VocabularyError, match=r"bad.txt:2: not a node line"):
        Orbslam3VO(K_IDEAL, BASELINE, WIDTH, HEIGHT, bad)
    with pytest.raises(ValueError, match="K must be a finite 3x3"):
        Orbslam3VO(np.eye(2), BASELINE, WIDTH, HEIGHT, vocabulary)
    with pytest.raises(ValueError, match="baseline_m"):
        Orbslam3VO(K_IDEAL, -0.1, WIDTH, HEIGHT, vocabulary)
    with pytest.raises(ValueError, match="frame_timeout_s"):
        Orbslam3VO(K_IDEAL, BASELINE, WIDTH, HEIGHT, vocabulary, frame_timeout_s=0)
    with pytest.raises(ValueError, match="settings override 'ThDepth'"):
        Orbslam3VO(K_IDEAL, BASELINE, WIDTH, HEIGHT, vocabulary, settings={"ThDepth": [1, 2]})
    # A settings file ORB-SLAM3 rejects: the worker dies while loading, the constructor says so.
    with pytest.raises(Orbslam3Error, match="did not start"):
        Orbslam3VO(
            K_IDEAL, BASELINE, WIDTH, HEIGHT, vocabulary, settings={"Camera.type": "NoSuchModel"}, start_timeout_s=60.0
        )
    assert _temp_dirs() <= before  # no settings directory left behind by any failed construction


def test_bad_frames_raise(vocabulary, sequence):
    vo = _vo(vocabulary)
    try:
        left, right, _ = sequence[0]
        with pytest.raises(ValueError, match="left must be a rectified grey uint8 image of shape"):
            vo.track(left[:, :100], right, 0.0)
        with pytest.raises(ValueError, match="t_s"):
            vo.track(left, right, float("inf"))
    finally:
        vo.close()


def test_settings_carry_the_rectified_calibration():
    s = orbslam3_settings(K_IDEAL, BASELINE, WIDTH, HEIGHT, overrides={"ThDepth": 60.0})
    assert s["Camera.bf"] == pytest.approx(FX * BASELINE)
    assert (s["Camera.fx"], s["Camera.cx"], s["Camera.width"]) == (FX, K_IDEAL[0, 2], WIDTH)
    assert s["ORBextractor.nFeatures"] == 2000 and s["ThDepth"] == 60.0 and s["Camera.k1"] == 0.0


def test_cli_orbslam3_backend(vocabulary, sequence, tmp_path):
    from gateway.cli.fuse import read_tum
    from gateway.cli.vo import main

    write_euroc(tmp_path / "seq", sequence[:20], StereoCalibration.ideal(WIDTH, HEIGHT, FX, BASELINE))
    out = tmp_path / "traj.tum"
    assert (
        main(
            [
                "--sequence",
                str(tmp_path / "seq"),
                "--backend",
                "orbslam3",
                "--vocabulary",
                str(vocabulary),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    tum = read_tum(out)
    assert len(tum.t_ns) == 20
    assert ate_m(tum.position, _truth_in_vo(sequence[:20])) < 0.05


def test_static_mask_is_blurred_out_before_orbslam3_sees_it(sequence):
    import cv2

    left = sequence[0][0].copy()
    left[80:160, 120:200] = (np.indices((80, 80)) // 10).sum(axis=0) % 2 * 200 + 25  # a checker "tool"
    mask = np.zeros(left.shape, bool)
    mask[76:164, 116:204] = True
    blanked = Orbslam3VO._blank(left, mask)
    np.testing.assert_array_equal(blanked[~mask], left[~mask])
    orb = cv2.ORB_create(2000)

    def on_tool(image):  # keypoints well inside the masked box
        return [kp for kp in orb.detect(image, None) if 124 <= kp.pt[0] < 196 and 84 <= kp.pt[1] < 156]

    assert len(on_tool(left)) > 30
    assert on_tool(blanked) == []


def test_without_pyorbslam3_the_backend_names_the_extra(vocabulary, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyorbslam3" else real(name, *a))
    with pytest.raises(Orbslam3Error, match=r"hdlr-gateway\[orbslam3\]"):
        _vo(vocabulary)
