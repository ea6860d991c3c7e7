"""The simulated CAN side (hub + CiA 406 nodes) in a spawned child process, for tests and benchmarks.

The child runs ``sim_drivers.can_devices.CanEncoderDevices`` with a truth function of the
system-wide monotonic clock, so the test process can evaluate the same truth at any
receipt timestamp.  The parent drives it through a pipe: faults, status, stop.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from typing import Any


def truth_value(spec: dict[str, Any], t_s: float) -> list[float]:
    """The true joint values at monotonic time ``t_s`` (seconds)."""
    if spec["kind"] == "sine":
        return [
            c + a * math.sin(2 * math.pi * t_s / p)
            for c, a, p in zip(spec["centre"], spec["amplitude"], spec["period_s"])
        ]
    if spec["kind"] == "ramp":  # q = (t - t0) * rate: the value tells when it was sampled
        return [(t_s - spec["t0_s"]) * spec["rate"]] * spec["n"]
    raise ValueError(f"unknown truth kind {spec['kind']!r}")


def _child(conn, config: dict[str, Any], joint_names: list[str], spec: dict[str, Any]) -> None:
    from sim_drivers.can_devices import CanEncoderDevices

    dev = CanEncoderDevices(config, joint_names, lambda: truth_value(spec, time.monotonic()))
    try:
        dev.start()
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", dev.port))
    try:
        while True:
            if not conn.poll(0.5):
                continue
            cmd, *args = conn.recv()
            try:
                if cmd == "stop":
                    break
                if cmd == "fault":
                    dev.set_fault(*args)
                    conn.send(("ok", None))
                elif cmd == "gateway_fault":
                    dev.set_gateway_fault(*args)
                    conn.send(("ok", None))
                elif cmd == "status":
                    conn.send(("ok", dev.status()))
                else:
                    conn.send(("error", f"unknown command {cmd!r}"))
            except Exception as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    except (EOFError, OSError):
        pass  # the parent went away
    finally:
        dev.stop()


class CanSimProcess:
    """Start/stop the child; ``fault``/``gateway_fault``/``status`` talk to it."""

    def __init__(self, config: dict[str, Any], joint_names: list[str], spec: dict[str, Any]) -> None:
        self.config, self.joint_names, self.spec = config, joint_names, spec
        self.proc: mp.Process | None = None
        self.conn = None
        self.port: int | None = None

    def start(self, timeout_s: float = 20.0) -> CanSimProcess:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(
            target=_child, args=(child, self.config, self.joint_names, self.spec), name="can-sim", daemon=True
        )
        self.proc.start()
        child.close()
        self.conn = parent
        if not parent.poll(timeout_s):
            self.kill()
            raise TimeoutError("CAN simulator child did not start")
        try:
            kind, value = parent.recv()
        except EOFError:
            kind, value = "error", f"the child exited (exit code {self.proc.exitcode})"
        if kind != "ready":
            self.kill()
            raise RuntimeError(f"CAN simulator child failed: {value}")
        self.port = value
        return self

    def _call(self, *msg: Any, timeout_s: float = 5.0) -> Any:
        assert self.conn is not None
        self.conn.send(msg)
        if not self.conn.poll(timeout_s):
            raise TimeoutError(f"CAN simulator child did not answer {msg!r}")
        kind, value = self.conn.recv()
        if kind != "ok":
            raise RuntimeError(value)
        return value

    def fault(self, node: int | str, fault: str, on: bool = True) -> None:
        self._call("fault", node, fault, on)

    def gateway_fault(self, fault: str, on: bool = True) -> None:
        self._call("gateway_fault", fault, on)

    def status(self) -> dict[str, Any]:
        return self._call("status")

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.proc is None:
            return
        try:
            if self.proc.is_alive() and self.conn is not None:
                self.conn.send(("stop",))
        except (OSError, BrokenPipeError):
            pass
        self.proc.join(timeout_s)
        self.kill()

    def kill(self) -> None:
        """SIGKILL: the hub and every node vanish at once."""
        if self.proc is not None:
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join(5.0)
            self.proc.close()
            self.proc = None
        if self.conn is not None:
            self.conn.close()
            self.conn = None
