"""Modbus TCP valve outputs (drivers/modbus_valves.py) against the simulated controller
(sim_drivers/modbus_valve_server.py), each in its own process on 127.0.0.1.

The controller runs in a spawn child; the driver runs here on an asyncio loop, reading a
real command slot through ``SlotReader`` as in the io process.  Times asserted are the
bounds the gateway relies on (``command_timeout_ms`` = 50 ms, write period 5 ms, the
controller's watchdog 100 ms) plus a margin for a loaded two-core machine.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from pydantic import ValidationError
from valve_rig import (
    DeviceProcess,
    FakeCore,
    assert_a_late_answer_keeps_the_link,
    free_port,
    run_async,
    wait_until,
    zero_and_disabled,
)

from drivers.base import HealthState
from drivers.modbus_valves import ModbusValves, ModbusValvesConfig, register_runs
from drivers.valve_link import fractions_resolution

JOINTS = ("rotation", "lift", "tilt", "wrist1", "wrist2", "wrist3")
COMMAND_TIMEOUT_S = 0.050
WATCHDOG_S = 0.100
MARGIN_S = 0.150  # scheduling slack on a loaded two-core CI machine


def driver_block(port: int = 1502, **over) -> dict:
    channels = [{"address": 2 + i, "joint": JOINTS[i]} for i in range(6)]
    channels[2].update(full_scale=1000, invert=True)  # a coarser, reversed channel
    block = {
        "type": "modbus_valves",
        "host": "127.0.0.1",
        "port": port,
        "unit_id": 1,
        "rate_hz": 200,
        "connect_timeout_ms": 500,
        "request_timeout_ms": 50,
        "reconnect_min_ms": 50,
        "reconnect_max_ms": 400,
        "channels": channels,
    }
    block.update(over)
    return block


DEVICE_CFG = {"watchdog_timeout_ms": WATCHDOG_S * 1000, "apply_rate_hz": 500}
COMMAND = np.array([0.25, -0.5, 0.333, 1.0, -1.0, 0.0001])


@pytest.fixture
def device():
    with DeviceProcess("modbus", driver_block(), DEVICE_CFG, port=0) as dev:
        yield dev


def make_driver(core: FakeCore, port: int, **over) -> ModbusValves:
    cfg = ModbusValvesConfig.model_validate(driver_block(port, **over))
    return ModbusValves(cfg, core.ctx(joint_names=JOINTS))


async def driving(core: FakeCore, device: DeviceProcess, drv: ModbusValves, valves=COMMAND) -> None:
    core.command(valves, enabled=True)
    await wait_until(lambda: drv.health().detail == "driving", 5.0, "driver driving")

    async def live():
        out = await device.aoutputs()
        return out.enabled and np.allclose(out.valves, np.clip(valves, -1, 1), atol=1e-3)

    await wait_until(live, 5.0, "controller outputs follow the command")


def scenario(body, port_of=lambda dev: dev.port, **driver_over):
    """Run ``body(core, device, drv)`` with a started driver; stop everything at the end."""

    def make(device):
        async def main():
            core = FakeCore()
            core.start()
            drv = make_driver(core, port_of(device), **driver_over)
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


# ------------------------------------------------------------------------------ config, map
def test_config_rejects_two_registers_on_one_address():
    block = driver_block()
    block["channels"][3]["address"] = 1  # the enable word's
    with pytest.raises(ValidationError, match=r"channels\[3\].address = 1 is also enable_address"):
        ModbusValvesConfig.model_validate(block)


def test_config_rejects_written_register_inside_status_block():
    with pytest.raises(ValidationError, match="lies in the status registers 16..18"):
        ModbusValvesConfig.model_validate(driver_block(heartbeat_address=17))


def test_write_runs_put_the_enable_last_when_enabling_and_first_when_disabling():
    regs = {0: 7, 1: 1, 2: 10, 3: 11, 40: 5}
    assert register_runs(regs, last_address=1) == [(40, [5]), (0, [7, 1, 10, 11])]
    regs = {0: 7, 40: 0, 2: 10}
    assert register_runs(regs, first_address=40) == [(40, [0]), (0, [7]), (2, [10])]


def test_start_refuses_a_channel_count_that_differs_from_the_command():
    async def main():
        core = FakeCore(n=5)
        try:
            drv = make_driver(core, 1502)
            with pytest.raises(ValueError, match="maps 6 valve channels but the core commands 5 valves"):
                await drv.start()
        finally:
            core.close()

    run_async(main)


# --------------------------------------------------------------------------- commands flow
def test_commands_reach_the_controller_within_the_scaling_resolution(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        out = await device.aoutputs()
        resolution = fractions_resolution(drv.channels)  # 1/1000 of the coarse channel
        assert np.max(np.abs(out.valves - COMMAND)) <= 0.5 * resolution + 1e-12
        assert abs(out.valves[2] - 0.333) <= 0.5e-3  # inverted, 1000 counts: still the commanded sign
        assert out.valves[5] == pytest.approx(0.0001, abs=0.5e-4)
        assert drv.output_path_ok and not drv.outputs_safe
        assert drv.health().state == HealthState.OK
        # Out-of-range commands are clipped to +-100 %, not wrapped around int16.
        await driving(core, device, drv, valves=[1.7, -3.0, 0, 0, 0, 0])
        out = await device.aoutputs()
        assert out.valves[0] == 1.0 and out.valves[1] == -1.0
        # Written at rate_hz (200 Hz), never in bursts (the lower bound allows for a loaded machine).
        w0, t0 = drv.counters["writes"], time.monotonic()
        await asyncio.sleep(0.5)
        rate = (drv.counters["writes"] - w0) / (time.monotonic() - t0)
        assert 0.4 * 200 <= rate <= 1.1 * 200, rate
        assert drv.counters["link_errors"] == 0 and drv.counters["rejected"] == 0

    run_async(scenario(body)(device))


def test_valve_commands_move_the_plant():
    with DeviceProcess("modbus", driver_block(), DEVICE_CFG, port=0, with_plant=True) as dev:

        async def body(core, device, drv):
            q0 = await asyncio.to_thread(device.plant_q)
            await driving(core, device, drv, valves=[0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
            t0 = time.monotonic()
            await asyncio.sleep(1.0)
            q1 = await asyncio.to_thread(device.plant_q)
            dt = time.monotonic() - t0
            # lift: max_speed 0.2 rad/s, deadband 0.05 -> (0.5-0.05)/0.95*0.2 = 0.095 rad/s
            moved = q1 - q0
            assert 0.5 * 0.095 * dt < moved[1] < 1.5 * 0.095 * (dt + 0.5)
            assert np.all(np.abs(np.delete(moved, 1)) < 0.01), moved
            core.command(np.zeros(6), enabled=False)
            await wait_until(lambda: zero_and_disabled(device.outputs()), 1.0, "outputs off")

        run_async(scenario(body)(dev))


# ------------------------------------------------------------------------ zero on any doubt
def test_halt_disabled_command_zeroes_and_clears_enable_within_command_timeout(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        core.command(COMMAND, enabled=False)
        took = await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "outputs zero after HALT")
        assert took <= COMMAND_TIMEOUT_S + MARGIN_S, f"zero after {took * 1e3:.0f} ms"
        await wait_until(lambda: drv.health().detail == "outputs zero: disabled", 1.0, "health says why")
        assert drv.outputs_safe and drv.output_path_ok and drv.health().state == HealthState.OK

    run_async(scenario(body)(device))


def test_stale_command_zeroes_outputs_once_older_than_command_timeout(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        core.frozen = True  # the core stops refreshing: its last command ages
        t0 = time.monotonic()
        await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "outputs zero on a stale command")
        took = time.monotonic() - t0
        assert 0.5 * COMMAND_TIMEOUT_S <= took <= COMMAND_TIMEOUT_S + MARGIN_S, took
        await wait_until(lambda: drv.health().detail == "outputs zero: core command stale", 1.0, "health says why")
        core.frozen = False
        await wait_until(lambda: drv.health().detail == "driving", 2.0, "driving again when fresh")

    run_async(scenario(body)(device))


def test_core_lost_force_safe_and_safe_state_zero_outputs_at_once(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        core.force_safe = True
        await drv.safe_state()  # what the io process does when the supervisor reports core_dead
        out = await device.aoutputs()
        assert zero_and_disabled(out) and drv.outputs_safe
        await asyncio.sleep(0.1)
        assert zero_and_disabled(await device.aoutputs())
        assert drv.health().detail == "outputs zero: core process lost"

    run_async(scenario(body)(device))


def test_non_finite_command_is_never_written(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        core.command([0.2, np.nan, 0, 0, 0, 0], enabled=True)
        await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "outputs zero on NaN")
        await wait_until(lambda: drv.health().detail == "outputs zero: command not finite", 1.0, "health says why")

    run_async(scenario(body)(device))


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
            assert drv.health().state == HealthState.STOPPED and drv.outputs_safe and not drv.output_path_ok
        finally:
            await drv.stop()
            await core.stop()
            core.close()

    run_async(main)


# --------------------------------------------------------------------- the controller's side
def test_controller_watchdog_zeroes_outputs_when_writes_stop_and_latches(device):
    from pymodbus.client import ModbusTcpClient

    client = ModbusTcpClient("127.0.0.1", port=device.port, timeout=2)
    try:
        assert client.connect()
        # heartbeat 1, enable, set-points: live at once
        assert not client.write_registers(0, [1, 1, 5000, 0, 0, 0, 0, 0], device_id=1).isError()
        out = device.outputs()
        assert out.enabled and out.valves[0] == 0.5
        t0 = time.monotonic()
        while device.outputs().enabled and time.monotonic() - t0 < 2.0:
            time.sleep(0.002)
        took = time.monotonic() - t0
        assert 0.8 * WATCHDOG_S <= took <= WATCHDOG_S + MARGIN_S, took
        out = device.outputs()
        assert zero_and_disabled(out) and out.watchdog_trips == 1
        status = client.read_holding_registers(16, count=3 + 6, device_id=1).registers
        assert status[0] & 0x0002 and status[1] == 1  # watchdog bit, one trip
        # Latched: a fresh heartbeat with the enable still set does not bring outputs back...
        assert not client.write_registers(0, [2, 1, 5000], device_id=1).isError()
        assert not device.outputs().enabled
        # ...a write with the enable cleared re-arms, and the next enable drives again.
        assert not client.write_registers(0, [3, 0], device_id=1).isError()
        assert not client.write_registers(0, [4, 1], device_id=1).isError()
        out = device.outputs()
        assert out.enabled and out.valves[0] == 0.5
        # The status registers are the controller's: writing them is refused.
        assert client.write_register(16, 0, device_id=1).isError()
    finally:
        client.close()


def test_driver_stall_trips_the_controller_watchdog_then_recovers(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        time.sleep(3 * WATCHDOG_S)  # the io process stalls: no writes, the loop is blocked
        out = await device.aoutputs()
        assert zero_and_disabled(out) and out.watchdog_trips >= 1

        async def live_again():
            out = await device.aoutputs()
            return out.enabled and np.allclose(out.valves, COMMAND, atol=1e-3)

        await wait_until(live_again, 2.0, "outputs live again after re-arming")
        # It saw the latched watchdog in the status and re-armed (enable edge) by itself.
        assert drv.counters["watchdog_trips_seen"] >= 1
        await wait_until(lambda: drv.health().detail == "driving", 1.0, "health back to driving")
        assert drv.output_path_ok and drv.health().state == HealthState.OK

    run_async(scenario(body)(device))


# ---------------------------------------------------------------------------------- faults
FAULT_HEALTH = {
    "drop_connection": "cannot connect to modbus 127.0.0.1",
    "stop_answering": "no answer within 50 ms",
    "reject_writes": "controller rejects writes: write 0..7: Modbus exception 4 (server device failure)",
    "controller_fault": "controller reports a fault (status 0x0004)",
}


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
        # The valves are zero within the controller's watchdog time whatever the fault.
        took = await wait_until(lambda: zero_and_disabled(device.outputs()), 2.0, "outputs zero")
        assert took <= WATCHDOG_S + MARGIN_S, f"zero after {took * 1e3:.0f} ms"
        await asyncio.sleep(0.3)
        assert not drv.output_path_ok and drv.health().state == HealthState.FAULT
        if fault in ("reject_writes", "controller_fault"):
            await wait_until(lambda: drv.outputs_safe, 1.0, "outputs known safe from the status read back")
        await device.aset_fault(fault, False)
        await wait_until(
            lambda: drv.health().detail == "driving", 3.0, f"recovery after {fault} (last: {drv.health().detail!r})"
        )
        assert drv.output_path_ok and drv.health().state == HealthState.OK
        out = await device.aoutputs()
        assert out.enabled and np.allclose(out.valves, COMMAND, atol=1e-3)

    run_async(scenario(body)(device))


def test_a_late_answer_is_tolerated_without_dropping_the_link(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        await assert_a_late_answer_keeps_the_link(device, drv, COMMAND)

    run_async(scenario(body)(device))


def test_with_no_missed_answer_allowed_a_late_answer_drops_the_link(device):
    async def body(core, device, drv):
        await driving(core, device, drv)
        await device.aset_fault("answer_late", True)
        await wait_until(lambda: drv.counters["link_errors"] >= 1, 3.0, "the link dropped")
        assert "no answer within 50 ms (1 in a row, 0 tolerated)" in drv.health().detail, drv.health().detail
        assert not drv.output_path_ok
        await device.aset_fault("answer_late", False)
        await wait_until(lambda: drv.health().detail == "driving", 3.0, "reconnected and driving")
        assert drv.counters["connects"] >= 2

    run_async(scenario(body, missed_answers_allowed=0)(device))


def test_unreachable_controller_is_a_fault_with_backoff_then_connects():
    port = free_port()

    async def main():
        core = FakeCore()
        core.start()
        drv = make_driver(core, port)
        try:
            await drv.start()  # nothing listens: no exception, a health state
            assert drv.health().state == HealthState.FAULT and not drv.output_path_ok
            assert f"cannot connect to modbus 127.0.0.1:{port}" in drv.health().detail
            await wait_until(lambda: drv.counters["link_errors"] >= 4, 5.0, "repeated connection attempts")
            assert "reconnect in 0.4 s" in drv.health().detail  # 0.05 doubled up to reconnect_max_ms
            with DeviceProcess("modbus", driver_block(), DEVICE_CFG, port=port) as dev:
                await driving(core, dev, drv)
                await drv.stop()
                assert zero_and_disabled(await dev.aoutputs())
        finally:
            await drv.stop()
            await core.stop()
            core.close()

    run_async(main)


def test_register_map_the_controller_lacks_fails_start_with_a_clear_error(device):
    async def main():
        core = FakeCore()
        drv = make_driver(core, device.port, heartbeat_address=100)
        try:
            with pytest.raises(RuntimeError, match=r"Modbus exception 2 \(illegal data address\)"):
                await drv.start()
            assert drv._client is None
        finally:
            core.close()

    run_async(main)
