"""The simulated OOI boards: the scene's markers sit round the point that sim/truth/ooi/<NAME> reports."""

import numpy as np

from core.se3 import make_transform, so3_exp
from sim_drivers.sim_stereo_vo import SimulatedCameraConfig
from sim_drivers.stereo_scene import Scene, board_markers, wall_facing


def test_board_markers_surround_the_point():
    entries = board_markers(0.1, -0.1, [10, 11, 12], 0.04, 0.08)
    xy = np.array([(e[2], e[3]) for e in entries])
    assert [e[0] for e in entries] == [10, 11, 12]
    np.testing.assert_allclose(xy.mean(axis=0), (0.1, -0.1), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(xy - (0.1, -0.1), axis=1), 0.08)


def test_the_truth_frame_is_the_scene_the_camera_renders():
    cfg = SimulatedCameraConfig.model_validate(
        {
            "type": "sim",
            "wall_distance_m": 0.75,
            "ooi_markers": [],
            "ooi_boards": [{"name": "board1", "x_m": 0.1, "y_m": -0.1, "marker_ids": [10, 11, 12]}],
        }
    )
    T_base_vo = make_transform(so3_exp(np.array([0.3, -1.2, 0.4])), np.array([4.6, -0.07, 0.9]))
    scene = Scene.facing_camera(T_base_vo, distance_m=cfg.wall_distance_m, ooi=cfg.all_ooi_markers(), texel_m=0.05)
    truth = wall_facing(T_base_vo, cfg.wall_distance_m) @ np.array([0.1, -0.1, 0.0, 1.0])
    centre = np.mean([scene.T_base_marker(i)[:3, 3] for i in (10, 11, 12)], axis=0)
    np.testing.assert_allclose(centre, truth[:3], atol=1e-9)
    # the board's normal (wall z) points back at the camera that the wall faces
    normal = wall_facing(T_base_vo, 0.75)[:3, 2]
    assert normal @ T_base_vo[:3, 2] < -0.999
