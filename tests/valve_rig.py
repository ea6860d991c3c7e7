"""Test rig for the field-bus valve sinks: a simulated controller in a spawn child, a core.

* ``DeviceProcess`` runs ``ModbusValveDevice`` or ``AdsValveDevice`` in a child started
  with ``spawn`` (its own interpreter, as a separate machine would be) and talks to it over
  a pipe: ``outputs()``, ``set_fault()``, ``plant_q()``, ``stop()``.  Optionally the
  controller's ``apply`` steps a simulated plant (``sim_drivers.plant``) in the child.
* ``FakeCore`` owns a real command slot (``SharedSegment`` + ``command_dtype``) and, from a
  thread, refreshes it like the core loop does, so the driver under test reads it through
  ``gateway.ipc.links.SlotReader`` exactly as in the io process.

Every loop here is bounded in count and time; the child exits by itself when the pipe
goes quiet (``valve_device_child.CHILD_IDLE_S``).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from valve_device_child import device_main

from drivers.base import DriverContext
from gateway.ipc.links import SlotReader
from gateway.ipc.mailbox import SegmentLayout, SharedSegment
from gateway.ipc.records import command_dtype

CTX = mp.get_context("spawn")
N = 6
CHILD_START_S = 30.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -------------------------------------------------------------------------- the parent side
class DeviceProcess:
    """A simulated valve controller in its own process."""

    def __init__(
        self,
        kind: str,
        driver_block: dict,
        device_cfg: dict | None = None,
        port: int | None = 0,
        with_plant: bool = False,
    ) -> None:
        self.kind = kind
        self._conn, child_conn = CTX.Pipe()
        self._lock = threading.Lock()
        self.proc = CTX.Process(
            target=device_main,
            name=f"sim-{kind}-valves",
            args=(kind, driver_block, device_cfg or {}, port, with_plant, child_conn),
            daemon=True,
        )
        self.proc.start()
        child_conn.close()
        if not self._conn.poll(CHILD_START_S):
            self.close()
            raise AssertionError(f"simulated {kind} valve controller did not start within {CHILD_START_S} s")
        try:
            status, value = self._conn.recv()
        except EOFError:
            self.close()
            raise AssertionError(
                f"simulated {kind} valve controller exited at start (exit code {self.proc.exitcode})"
            ) from None
        if status != "ready":
            self.close()
            raise AssertionError(f"simulated {kind} valve controller failed to start: {value}")
        self.port = value

    def _ask(self, *msg: Any, timeout_s: float = 10.0) -> Any:
        with self._lock:
            self._conn.send(msg)
            if not self._conn.poll(timeout_s):
                raise AssertionError(f"simulated controller did not answer {msg[0]!r} within {timeout_s} s")
            return self._conn.recv()

    def outputs(self) -> Any:
        return self._ask("outputs")

    def set_fault(self, name: str, on: bool) -> None:
        assert self._ask("fault", name, on) == "ok"

    def plant_q(self) -> np.ndarray:
        return self._ask("plant")

    async def aoutputs(self) -> Any:
        return await asyncio.to_thread(self.outputs)

    async def aset_fault(self, name: str, on: bool) -> None:
        await asyncio.to_thread(self.set_fault, name, on)

    def close(self) -> None:
        with contextlib.suppress(OSError, EOFError, BrokenPipeError):
            with self._lock:
                self._conn.send(("stop",))
                if self._conn.poll(10.0):
                    self._conn.recv()
        self.proc.join(10.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5.0)
        self._conn.close()

    def __enter__(self) -> DeviceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FakeCore:
    """The core's side of the command slot: refreshes ``t_ns`` at ``rate_hz`` while started.

    It writes from a thread of its own, as the core process does from another process, so
    a stalled asyncio loop (the io process's) does not stop the command from being fresh.
    """

    def __init__(self, n: int = N, rate_hz: float = 1000.0) -> None:
        layout = SegmentLayout()
        layout.add_slot("command", command_dtype(n))
        self.segment = SharedSegment(layout, create=True)
        self.slot = self.segment.slot("command")
        self.n = n
        self.period = 1.0 / rate_hz
        self.valves = np.zeros(n)
        self.enabled = False
        self.frozen = False  # True: t_ns is no longer refreshed (the core stalled)
        self.force_safe = False  # what the io process's ``force_safe`` reports (core dead)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.write()

    def write(self) -> None:
        with self._lock:
            self.slot.write(t_ns=time.monotonic_ns(), valves=self.valves, enabled=self.enabled, mode=3)

    def command(self, valves: Any, enabled: bool = True) -> None:
        self.valves = np.asarray(valves, dtype=float)
        self.enabled = enabled
        self.write()

    def ctx(self, name: str = "valves", joint_names: tuple[str, ...] = ()) -> DriverContext:
        return DriverContext(
            name=name,
            commands=SlotReader(self.slot),
            joint_names=joint_names,
            command_timeout_ms=50.0,
            core_lost=lambda: self.force_safe,
        )

    def _run(self) -> None:
        deadline = time.monotonic() + 300.0
        while not self._stop.wait(self.period) and time.monotonic() < deadline:
            if not self.frozen:
                self.write()

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="fake-core", daemon=True)
        self._thread.start()

    async def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self.segment.close()
        self.segment.unlink()


async def wait_until(pred: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.002) -> float:
    """Seconds until ``pred()`` is truthy (async predicates allowed); AssertionError after ``timeout_s``."""
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    last: Any = None
    while True:
        last = pred()
        if asyncio.iscoroutine(last):
            last = await last
        if last:
            return time.monotonic() - t0
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not reached within {timeout_s} s")
        await asyncio.sleep(poll_s)


def run_async(coro_fn: Callable[[], Any], timeout_s: float = 60.0) -> Any:
    """Run a test scenario on a fresh loop; an exception that escaped into the loop fails it."""
    escaped: list[Any] = []

    async def main() -> Any:
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda _loop, context: escaped.append(context))
        return await asyncio.wait_for(coro_fn(), timeout=timeout_s)

    result = asyncio.run(main())
    assert not escaped, f"exceptions escaped into the event loop: {escaped}"
    return result


def zero_and_disabled(out: Any) -> bool:
    return (not out.enabled) and bool(np.all(out.valves == 0.0)) and not out.status_word & 0x0001


async def assert_a_late_answer_keeps_the_link(device: DeviceProcess, drv: Any, command: np.ndarray) -> None:
    """The controller answers late (``answer_late``) until the sink has missed one answer: the
    output path stays ok on every 1 ms sample until driving again, the link is never dropped,
    and the controller's outputs follow ``command`` afterwards."""
    seen: list[bool] = []
    done = asyncio.Event()

    async def sample() -> None:
        while not done.is_set():
            seen.append(bool(drv.output_path_ok))
            await asyncio.sleep(0.001)

    sampler = asyncio.create_task(sample())
    try:
        await device.aset_fault("answer_late", True)
        await wait_until(lambda: drv.counters["missed_answers"] >= 1, 3.0, "a missed answer")
        await device.aset_fault("answer_late", False)
        await wait_until(lambda: drv.health().detail == "driving", 3.0, "driving again after the late answer")
    finally:
        done.set()
        await sampler
    assert seen and all(seen), "the output path stayed ok through a tolerated late answer"
    assert drv.counters["connects"] == 1 and drv.counters["link_errors"] == 0, drv.counters
    out = await device.aoutputs()
    assert out.enabled and np.allclose(out.valves, command, atol=1e-3)
