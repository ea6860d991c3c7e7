"""core.positioning.local_calibration: each method recovers a known rotation from synthetic displacements."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.positioning.local_calibration import (
    DegenerateCalibration,
    kinematic_calibration,
    line_equation_calibration,
    trajectory_matching_calibration,
)

R_TRUE = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()


def angle_deg(Ra, Rb):
    return math.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude())


def asymmetric_path(depth=0.04):
    # an asymmetric path in camera coordinates (x, y in the image plane, z the optical axis)
    return np.array(
        [
            [0, 0, 0],
            [0.10, 0, 0],
            [0.10, 0.06, depth],
            [-0.04, 0.10, 0],
            [-0.07, -0.05, -depth],
            [0.03, -0.08, 0.5 * depth],
        ]
    )


def circle_path(n=8, r=0.08):
    a = np.arange(n) * 2 * math.pi / n
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(n)])


def observe(d_cam, R=R_TRUE, noise=0.0, rng=None, offset=(0.3, -0.2, 1.0)):
    d_kin = d_cam @ R.T + np.asarray(offset)
    obs = d_cam + (rng.normal(0, noise, d_cam.shape) if noise else 0.0)
    return d_kin, obs


@pytest.mark.parametrize("depth, dimension", [(0.04, "3d"), (0.0, "plane")])
def test_trajectory_matching_noise_free(depth, dimension):
    d_kin, d_cam = observe(asymmetric_path(depth))
    cal = trajectory_matching_calibration(d_kin, d_cam)
    assert angle_deg(cal.R_base_cam, R_TRUE) <= 0.05
    assert cal.dimension == dimension and cal.residual_m < 1e-9 and cal.method == "trajectory"


def test_line_equation_noise_free():
    d_kin, d_cam = observe(circle_path())
    cal = line_equation_calibration(d_kin, d_cam)
    assert angle_deg(cal.R_base_cam, R_TRUE) <= 0.05
    assert cal.method == "line" and cal.residual_m < 1e-9


@pytest.mark.parametrize("method, path", [("trajectory", asymmetric_path()), ("line", circle_path())])
def test_with_noise_the_error_is_within_the_reported_bound(method, path):
    fit = trajectory_matching_calibration if method == "trajectory" else line_equation_calibration
    rng = np.random.default_rng(7)
    inside = 0
    for _ in range(50):
        d_kin, d_cam = observe(path, noise=0.001, rng=rng)
        cal = fit(d_kin, d_cam)
        assert 0.0 < cal.bound_deg < 5.0
        inside += angle_deg(cal.R_base_cam, R_TRUE) <= cal.bound_deg
    assert inside >= 48  # a 3σ bound: (nearly) always


def test_trajectory_matching_rejects_an_outlier():
    d_cam = np.vstack([asymmetric_path(), [[0.05, 0.02, 0.01], [-0.02, 0.04, -0.02]]])
    d_kin, obs = observe(d_cam)
    obs[2] += [0.05, -0.03, 0.02]  # one waypoint's look went wrong (a misdetection)
    cal = trajectory_matching_calibration(d_kin, obs)
    assert cal.inliers == len(d_cam) - 1
    assert angle_deg(cal.R_base_cam, R_TRUE) <= 0.05


def test_degenerate_paths_are_refused_with_the_reason():
    line = np.column_stack([np.linspace(0, 0.2, 6), np.zeros(6), np.zeros(6)])
    with pytest.raises(DegenerateCalibration, match="line"):
        trajectory_matching_calibration(*observe(line))
    with pytest.raises(DegenerateCalibration, match="too short"):
        trajectory_matching_calibration(*observe(asymmetric_path() * 0.01))
    with pytest.raises(DegenerateCalibration, match="not a circle"):
        line_equation_calibration(*observe(circle_path() * [1.0, 0.2, 1.0]))
    with pytest.raises(DegenerateCalibration, match="at least 4"):
        trajectory_matching_calibration(*observe(asymmetric_path()[:3]))
    with pytest.raises(ValueError, match="pair up"):
        trajectory_matching_calibration(np.zeros((5, 3)), np.zeros((6, 3)))


def test_kinematic_is_the_model_rotation():
    Rb, Rc = Rotation.from_rotvec([0, 0, 1]).as_matrix(), Rotation.from_rotvec([0.5, 0, 0]).as_matrix()
    cal = kinematic_calibration(Rb, Rc)
    np.testing.assert_allclose(cal.R_base_cam, Rb @ Rc)
    assert cal.method == "kinematic" and cal.dimension == "none"
