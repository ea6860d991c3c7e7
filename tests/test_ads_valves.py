"""Beckhoff ADS valve outputs (drivers/ads_valves.py) against the simulated PLC
(sim_drivers/ads_valve_device.py, pyads' test server), each in its own process on 127.0.0.1.

pyads is the optional ``ads`` extra: the tests that talk ADS skip, saying so, only when
``import pyads`` fails; the error a missing pyads gives is tested either way.  The test
server takes a free loopback port, which the driver reaches as ``ip_address:
"127.0.0.1:<port>"``, so these tests do not need TCP 48898 to be free.
"""

from __future__ import annotations

import asyncio
import importlib.util
import sys
import time

import numpy as np
import pytest
from pydantic import ValidationError
from valve_rig import (
    DeviceProcess,
    FakeCore,
    assert_a_late_answer_keeps_the_link,
    run_async,
    wait_until,
    zero_and_disabled,
)

from drivers.ads_valves import AdsValves, AdsValvesConfig, classify_ads_error
from drivers.base import HealthState
from drivers.valve_link import LinkDown, MapMismatch, Rejected, fractions_resolution

needs_pyads = pytest.mark.skipif(
    importlib.util.find_spec("pyads") is None, reason="pyads (the optional 'ads' extra) is not installed"
)

JOINTS = ("rotation", "lift", "tilt", "wrist1", "wrist2", "wrist3")
COMMAND_TIMEOUT_S = 0.050
WATCHDOG_S = 0.100
MARGIN_S = 0.150  # scheduling slack on a loaded two-core CI machine
COMMAND = np.array([0.25, -0.5, 0.333, 1.0, -1.0, 0.0001])
DEVICE_CFG = {"watchdog_timeout_ms": WATCHDOG_S * 1000, "apply_rate_hz": 500}


def driver_block(port: int = 48898, **over) -> dict:
    channels = [{"symbol": f"GVL_Valves.aSetpoint[{i + 1}]", "joint": JOINTS[i]} for i in range(6)]
    channels[2].update(full_scale=1000, invert=True)
    block = {
        "type": "ads_valves",
        "ams_net_id": "127.0.0.1.1.1",
        "ams_port": 851,
        "ip_address": f"127.0.0.1:{port}",
        "rate_hz": 200,
        "connect_timeout_ms": 500,
        "request_timeout_ms": 50,
        "reconnect_min_ms": 50,
        "reconnect_max_ms": 400,
        "channels": channels,
    }
    block.update(over)
    return block


@pytest.fixture
def device():
    with DeviceProcess("ads", driver_block(), DEVICE_CFG, port=0) as dev:
        yield dev


def make_driver(core: FakeCore, port: int = 48898, **over) -> AdsValves:
    return AdsValves(AdsValvesConfig.model_validate(driver_block(port, **over)), core.ctx(joint_names=JOINTS))


async def driving(core, device, drv, valves=COMMAND) -> None:
    core.command(valves, enabled=True)
    await wait_until(lambda: drv.health().detail == "driving", 5.0, f"driver driving ({drv.health().detail!r})")

    async def live():
        out = await device.aoutputs()
        return out.enabled and np.allclose(out.valves, np.clip(valves, -1, 1), atol=1e-3)

    await wait_until(live, 5.0, "controller outputs follow the command")


def scenario(body, **driver_over):
    def make(device):
        async def main():
            core = FakeCore()
            core.start()
            drv = make_driver(core, device.port, **driver_over)
            try:
                await drv.start()
                await body(core, device, drv)
                assert drv._task is not None and not drv._task.done(), "the driver's write task died"
            finally:
                await drv.stop()
                await core.stop()
                core.close()

        return main

    return make


# ------------------------------------------------------------------------ without a device
def test_config_rejects_a_symbol_written_twice_whatever_its_case():
    block = driver_block()
    block["channels"][1]["symbol"] = "gvl_valves.BENABLE"
    with pytest.raises(ValidationError, match=r"channels\[1\].symbol = 'gvl_valves.BENABLE' is also enable_symbol"):
        AdsValvesConfig.model_validate(block)


def test_config_rejects_an_ams_net_id_that_is_not_six_bytes():
    with pytest.raises(ValidationError, match="ams_net_id"):
        AdsValvesConfig.model_validate(driver_block(ams_net_id="127.0.0.1.1"))
    with pytest.raises(ValidationError, match="each of the six parts must be 0..255"):
        AdsValvesConfig.model_validate(driver_block(ams_net_id="127.0.0.1.1.256"))


def test_ads_error_codes_map_to_link_down_rejected_and_map_mismatch():
    class FakeADSError(Exception):
        def __init__(self, code: int) -> None:
            super().__init__(f"code {code}")
            self.err_code, self.msg = code, f"code {code}"

    assert isinstance(classify_ads_error(FakeADSError(1861), "write"), LinkDown)  # timeout elapsed
    assert isinstance(classify_ads_error(FakeADSError(6), "write"), LinkDown)  # target port not found
    assert isinstance(classify_ads_error(FakeADSError(-1), "write"), LinkDown)  # socket gone
    assert isinstance(classify_ads_error(FakeADSError(0x704), "write"), Rejected)  # not permitted
    assert isinstance(classify_ads_error(FakeADSError(0x710), "write"), MapMismatch)  # symbol not found
    assert isinstance(classify_ads_error(FakeADSError(0x711), "write"), MapMismatch)  # online change


def test_missing_pyads_fails_start_with_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyads", None)  # import pyads -> ImportError

    async def main():
        core = FakeCore()
        try:
            drv = make_driver(core)
            hint = r"needs pyads, an optional extra: pip install 'hdlr-gateway\[ads\]'"
            with pytest.raises(RuntimeError, match=hint):
                await drv.start()
        finally:
            core.close()

    run_async(main)


# ------------------------------------------------------------------------------ with the PLC
@needs_pyads
def test_commands_reach_the_plc_within_the_scaling_resolution(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        out = await device.aoutputs()
        assert np.max(np.abs(out.valves - COMMAND)) <= 0.5 * fractions_resolution(drv.channels) + 1e-12
        assert drv.output_path_ok and not drv.outputs_safe and drv.health().state == HealthState.OK
        w0, t0 = drv.counters["writes"], time.monotonic()
        await asyncio.sleep(0.5)
        rate = (drv.counters["writes"] - w0) / (time.monotonic() - t0)
        assert 0.4 * 200 <= rate <= 1.1 * 200, rate

    run_async(scenario(body)(device))


@needs_pyads
def test_halt_stale_and_core_lost_zero_outputs_within_command_timeout(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        core.command(COMMAND, enabled=False)  # HALT
        took = await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "zero after HALT")
        assert took <= COMMAND_TIMEOUT_S + MARGIN_S, f"zero after {took * 1e3:.0f} ms"
        await wait_until(lambda: drv.health().detail == "outputs zero: disabled", 1.0, "health says why")
        await driving(core, device, drv)
        core.frozen = True  # stale
        t0 = time.monotonic()
        await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "zero on a stale command")
        assert 0.5 * COMMAND_TIMEOUT_S <= time.monotonic() - t0 <= COMMAND_TIMEOUT_S + MARGIN_S
        await wait_until(lambda: drv.health().detail == "outputs zero: core command stale", 1.0, "health says why")
        core.frozen = False
        await driving(core, device, drv)
        core.force_safe = True  # core lost
        await drv.safe_state()
        assert zero_and_disabled(await device.aoutputs()) and drv.outputs_safe
        await wait_until(lambda: drv.health().detail == "outputs zero: core process lost", 1.0, "health says why")

    run_async(scenario(body)(device))


@needs_pyads
def test_plc_watchdog_zeroes_outputs_when_the_driver_stalls_then_it_rearms(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        time.sleep(3 * WATCHDOG_S)  # the io loop is blocked: no writes
        out = await device.aoutputs()
        assert zero_and_disabled(out) and out.watchdog_trips >= 1

        async def live_again():
            out = await device.aoutputs()
            return out.enabled and np.allclose(out.valves, COMMAND, atol=1e-3)

        await wait_until(live_again, 2.0, "outputs live again after re-arming")
        assert drv.counters["watchdog_trips_seen"] >= 1

    run_async(scenario(body)(device))


FAULT_HEALTH = {
    "drop_connection": "cannot connect to ads 127.0.0.1.1.1:851",
    "stop_answering": "timeout elapsed",
    "reject_writes": "controller rejects writes: sum write: reading/writing not permitted (1796)",
    "controller_fault": "controller reports a fault (status 0x0004)",
}


@needs_pyads
@pytest.mark.parametrize("fault", list(FAULT_HEALTH))
def test_fault_gives_documented_health_output_path_down_and_recovers(device, fault):
    async def body(core, device, drv):
        await driving(core, device, drv)
        await device.aset_fault(fault, True)
        await wait_until(
            lambda: FAULT_HEALTH[fault] in drv.health().detail and drv.health().state == HealthState.FAULT,
            3.0,
            f"health for {fault} (last: {drv.health().detail!r})",
        )
        assert drv.health().state == HealthState.FAULT and not drv.output_path_ok
        took = await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "outputs zero")
        assert took <= WATCHDOG_S + MARGIN_S, f"zero after {took * 1e3:.0f} ms"
        await asyncio.sleep(0.3)
        assert not drv.output_path_ok and drv.health().state == HealthState.FAULT
        await device.aset_fault(fault, False)
        await wait_until(
            lambda: drv.health().detail == "driving", 3.0, f"recovery after {fault} (last: {drv.health().detail!r})"
        )
        assert drv.output_path_ok
        out = await device.aoutputs()
        assert out.enabled and np.allclose(out.valves, COMMAND, atol=1e-3)

    run_async(scenario(body)(device))


@needs_pyads
def test_a_late_answer_is_tolerated_without_dropping_the_link(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        await assert_a_late_answer_keeps_the_link(device, drv, COMMAND)

    run_async(scenario(body)(device))


@needs_pyads
def test_stop_leaves_outputs_zero_and_disabled(device):
    async def main():
        core = FakeCore()
        core.start()
        drv = make_driver(core, device.port)
        try:
            await drv.start()
            await driving(core, device, drv)
            await drv.stop()
            assert zero_and_disabled(await device.aoutputs())
            assert drv.health().state == HealthState.STOPPED and drv.outputs_safe
        finally:
            await drv.stop()
            await core.stop()
            core.close()

    run_async(main)


@needs_pyads
def test_symbol_the_plc_lacks_fails_start_with_a_clear_error(device):
    async def main():
        core = FakeCore()
        drv = make_driver(core, device.port, heartbeat_symbol="GVL_Valves.nNoSuchHeartbeat")
        try:
            with pytest.raises(RuntimeError, match="symbol not found"):
                await drv.start()
        finally:
            await drv.stop()
            core.close()

    run_async(main)
