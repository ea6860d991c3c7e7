"""gateway.runtime.positioning_service: command validation against the config, and the sequence's
view built from a telemetry record and the target slot."""

import numpy as np
import pytest

from gateway.bus.commands import CommandError, GotoPayload
from gateway.config import parse_config
from gateway.ipc.records import CONTROLLERS, MODES, TARGET, telemetry_dtype
from gateway.runtime.positioning_service import PositioningService
from tests.harness import DEFAULT_YAML


def config(**positioning):
    import yaml

    data = yaml.safe_load(DEFAULT_YAML.read_text())
    data["positioning"] = {
        "oois": {"board1": {"marker_ids": [10, 11, 12]}},
        "tool_point_tcp": [0, 0, 0.25],
        **positioning,
    }
    return parse_config(data, "<test>")


def target_record(ids=(1, 2, 3, 10, 11, 12), seen=True, count=5):
    rec = np.zeros(1, TARGET)[0]
    rec["count"] = count
    rec["t_ns"] = 123
    rec["n_ooi"] = len(ids)
    rec["tool"]["id"] = 0
    rec["tool"]["seen"] = rec["tool"]["valid"] = seen
    rec["tool"]["position"] = (0.0, 0.0, 0.23)
    rec["tool"]["quaternion"] = (0.0, 1.0, 0.0, 0.0)
    for i, marker_id in enumerate(ids):
        m = rec["ooi"][i]
        m["id"] = marker_id
        m["seen"] = m["valid"] = seen
        m["position"] = (0.1 * (i % 3) - 0.1, 0.05 * (i % 2), 0.6)
        m["quaternion"] = (0.0, 1.0, 0.0, 0.0)
    return rec


def goto(**kw):
    return GotoPayload(**{"ooi": "board1", **kw})


@pytest.mark.parametrize(
    "payload, target, match",
    [
        (goto(ooi="board9"), target_record(), "ooi: unknown OOI 'board9' \\(known: board1\\)"),
        (goto(calibration="reuse"), target_record(), "calibration: 'reuse' but no local calibration"),
        (goto(), target_record(ids=(1, 2, 3)), "marker ids \\[10, 11, 12\\] that the camera's markers.ooi_ids do not"),
    ],
)
def test_start_refuses_naming_the_field(payload, target, match):
    service = PositioningService(config())
    with pytest.raises(CommandError, match=match):
        service.start(payload, target)
    assert not service.active and service.sequence is None  # nothing started, nothing moves


def test_start_and_abort():
    service = PositioningService(config())
    answer = service.start(goto(tolerance_m=0.002, calibration="none"), target_record())
    assert answer == {"ooi": "board1", "phase": "looking", "calibration": "none"}
    assert service.active and service.sequence.p.tolerance_m == 0.002
    assert service.abort("operator abort") and not service.active
    assert service.sequence.phase == "aborted" and service.sequence.reason == "operator abort"
    assert not service.abort("again")  # nothing to abort


def test_inputs_from_telemetry_and_target_slot():
    cfg = config()
    service = PositioningService(cfg)
    service.start(goto(calibration="none"), target_record())
    rec = np.zeros(1, telemetry_dtype(6, 6))[0]
    q = np.array([0.0, 0.3, -0.8, 0.0, 0.5, 0.0])
    T = cfg.kinematics.chain().forward(q)
    rec["t_ns"] = 5_000
    rec["mode"] = MODES.index("FUSED")
    rec["controller"] = CONTROLLERS.index("joint_goto")
    rec["joint_positions"] = q
    rec["joint_valid"] = True
    rec["kinematic"]["T"] = T
    rec["kinematic"]["valid"] = True
    inp = service.inputs(rec, target_record())
    assert inp.controller == "joint_goto" and not inp.halt and np.allclose(inp.q, q) and np.allclose(inp.T_base_tcp, T)
    assert inp.target_valid and inp.target_t_ns == 123
    # the OOI is the middle of its own markers (ids 10-12, slots 3-5), not of every OOI marker
    expected = np.mean([target_record()["ooi"][i]["position"] for i in (3, 4, 5)], axis=0)
    assert np.allclose(inp.T_cam_ooi[:3, 3], expected)
    assert np.allclose(inp.T_cam_tool[:3, 3], (0.0, 0.0, 0.23))
    # a board marker unseen: no target; HALT and invalid encoders come through
    rec["mode"] = MODES.index("HALT")
    rec["halt_mask"] = 1
    rec["joint_valid"][2] = False
    inp = service.inputs(rec, target_record(seen=False))
    assert inp.halt and "no visual TCP source" in inp.halt_reason and inp.q is None and not inp.target_valid


def test_config_positioning_section_is_checked():
    with pytest.raises(Exception, match="positioning.oois.board1.marker_ids"):
        config(oois={"board1": {"marker_ids": [4, 4]}})
    with pytest.raises(Exception, match="positioning.look_frames"):
        config(look_frames=0)
