"""The stereo_vo driver on the sim camera, end to end in one process: the synthetic stereo camera rendered from a
moving plant, tracked by the real VO backend, markers detected; what reaches the SLAM and
target mailboxes.  (The gateway-level test is in tests/test_camera_integration.py.)"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from core.se3 import pose_from_transform, transform_from_pose, transform_inverse
from drivers.base import DriverContext, HealthState
from drivers.stereo_vo import StereoVo, StereoVoConfig
from gateway.ipc.records import SIM_FAULTS, sim_truth_dtype
from sim_drivers.plant import Plant, default_hiab033_params


class FakeSim:
    """The simulation's truth slot as the camera process reads it, from a plant moving on
    its script (sped up so that a few seconds hold real motion)."""

    def __init__(self, speedup: float = 3.0) -> None:
        self.plant = Plant(default_hiab033_params())
        self.t0 = time.monotonic_ns()
        self.speedup = speedup
        self.plant.reset(self.plant.params.script.position(0.0), 0.0)
        self.T_base_vo = self.plant.T_base_cam()
        self.faults_rec = np.zeros(1, SIM_FAULTS)[0]
        self.rec = np.zeros(1, sim_truth_dtype(6))[0]

    def truth(self):
        now = time.monotonic_ns()
        t_s = (now - self.t0) * 1e-9 * self.speedup
        self.plant.reset(self.plant.params.script.position(t_s), t_s)
        self.rec["t_ns"] = now
        for name, T in (
            ("camera", self.plant.T_base_cam()),
            ("tcp", self.plant.T_base_tcp()),
            ("tool", self.plant.T_base_tool()),
            ("camera_in_vo", transform_inverse(self.T_base_vo) @ self.plant.T_base_cam()),
        ):
            p, q = pose_from_transform(T)
            self.rec[name]["position"], self.rec[name]["quaternion"] = p, q
        return self.rec

    def faults(self):
        return self.faults_rec


class Samples:
    def __init__(self) -> None:
        self.samples = []

    def write(self, t_ns, valid, **fields):
        self.samples.append({"t_ns": t_ns, "valid": bool(valid), **fields})


def _driver(sim, **cfg):
    config = StereoVoConfig(
        type="stereo_vo",
        camera={"type": "sim", "fps": 10},
        markers={"tool_id": 0, "ooi_ids": [1, 2, 3], "size_m": 0.25, "sizes_m": {0: 0.04}},
        **cfg,
    )
    targets = []
    out = Samples()
    ctx = DriverContext(name="slam", output=out, sim=sim, target=lambda msg, n: targets.append(msg))
    return StereoVo(config, ctx), out, targets


@pytest.mark.timeout(90)
def test_rendered_camera_is_tracked_in_the_vo_frame_and_sees_the_markers():
    sim = FakeSim()
    drv, out, targets = _driver(sim)

    async def run():
        await drv.start()
        deadline = time.monotonic() + 40
        while drv.tracked < 30 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await drv.stop()

    asyncio.run(run())
    valid = [s for s in out.samples if s["valid"]]
    assert len(valid) >= 30, (len(out.samples), drv.health())
    # anchored at the true start pose in the vo frame, then the VO's own estimate: compare
    # each pose with the truth at its stamp (the plant is a pure function of time)
    errors = []
    for s in valid:
        t_s = (s["t_ns"] - sim.t0) * 1e-9 * sim.speedup
        sim.plant.reset(sim.plant.params.script.position(t_s), t_s)
        truth = transform_inverse(sim.T_base_vo) @ sim.plant.T_base_cam()
        est = transform_from_pose(np.asarray(s["position"]), np.asarray(s["quaternion"]))
        errors.append(np.linalg.norm(est[:3, 3] - truth[:3, 3]))
    assert np.median(errors) < 0.03, np.percentile(errors, [50, 90, 100])
    travelled = np.linalg.norm(np.diff([s["position"] for s in valid], axis=0), axis=1).sum()
    assert travelled > 0.05  # it moved, and was followed


@pytest.mark.timeout(90)
def test_tool_and_ooi_markers_reach_the_target_writer():
    sim = FakeSim(speedup=0.0)  # the crane at its start pose: every OOI marker in view
    drv, out, targets = _driver(sim)

    async def run():
        await drv.start()
        deadline = time.monotonic() + 40
        while len(targets) < 8 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await drv.stop()

    asyncio.run(run())
    assert len(targets) >= 8, drv.health()
    last = targets[-1]
    assert last["frame"] == "cam" and last["tool"]["id"] == 0 and last["tool"]["valid"], last
    # the tool marker is rigid on the TCP: about 0.25 m in front of the camera
    assert 0.1 < np.linalg.norm(last["tool"]["position"]) < 0.4
    assert {o["id"] for o in last["ooi"] if o["valid"]} == {1, 2, 3}, last["ooi"]
    # the offset from the tool to the OOI markers' middle: the wall, 2.5 m ahead
    assert last["valid"] and 2.0 < last["offset"]["distance_m"] < 3.0


@pytest.mark.timeout(90)
def test_covered_lens_makes_the_source_unavailable_and_it_comes_back():
    sim = FakeSim(speedup=1.0)
    drv, out, _ = _driver(sim)
    states = []

    async def run():
        await drv.start()
        deadline = time.monotonic() + 40
        while drv.tracked < 10 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        n_before = len(out.samples)
        sim.faults_rec["invalid_camera"] = True
        await asyncio.sleep(1.5)
        states.append(drv.health().state)
        covered = out.samples[n_before:]
        sim.faults_rec["invalid_camera"] = False
        tracked = drv.tracked
        deadline = time.monotonic() + 30
        while drv.tracked < tracked + 5 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        states.append(drv.health().state)
        await drv.stop()
        return covered

    covered = asyncio.run(run())
    assert covered and not any(s["valid"] for s in covered[2:])
    assert states == [HealthState.DEGRADED, HealthState.OK]
    assert out.samples[-1]["valid"]


def test_stopped_frames_are_a_fault_after_the_timeout():
    sim = FakeSim()
    drv, out, _ = _driver(sim, frame_timeout_ms=500)

    async def run():
        await drv.start()
        deadline = time.monotonic() + 40
        while drv.frames < 3 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        sim.faults_rec["stop_camera"] = True
        await asyncio.sleep(1.0)
        h = drv.health()
        state, detail = h.state, h.detail
        await drv.stop()
        return state, detail

    state, detail = asyncio.run(run())
    assert state == HealthState.FAULT and "no frame" in detail


def test_without_the_simulation_start_fails_clearly():
    config = StereoVoConfig(type="stereo_vo", camera={"type": "sim"})
    drv = StereoVo(config, DriverContext(name="slam", output=Samples()))
    with pytest.raises(RuntimeError, match="needs the simulation"):
        asyncio.run(drv.start())
