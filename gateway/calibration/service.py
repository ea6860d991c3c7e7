"""Live calibration in the io process: ``cmd/calibration/{start,stop,status,apply}``
(docs/methods.md §6, P-III; docs/architecture.md "Processes").

``start {source: "slam"|"marker", max_duration_s?}`` records two trajectories from the
running pipeline: the kinematic TCP from the telemetry records io drains anyway
(subsampled to ``calibration.robot_rate_hz``) and the raw sensor pose ``T_world_sensor``
from the source's mailbox slot (each new sample once).  ``stop {method?, estimate_delay?}``
ends the recording and solves in a spawned worker process, so that neither the io event
loop (its heartbeat, the valves) nor the core loop waits for it; a client polls ``status``
(``stop`` and ``apply`` answer with the same status).  ``apply {}`` writes the extrinsics
YAML into ``calibration.output_dir`` and hands a config with the new
``sources.<name>.extrinsics`` to the core, as ``config/reload`` does.

The io loop calls :meth:`on_telemetry` and :meth:`poll` under the bus's state lock; the
handlers take that lock only for their short state changes, and write the recording, spawn
the solver and write the extrinsics without it, so the loop never waits on file I/O.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import multiprocessing
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from gateway.bus.commands import (
    CalibrationStartPayload,
    CalibrationStopPayload,
    CommandError,
    NoPayload,
)

KIND_OF_SOURCE = {"slam": "eye-in-hand", "marker": "eye-to-hand"}
STATES = ("idle", "recording", "recorded", "solving", "done", "failed", "applied")


def solve_recording(
    method: str,
    robot_t: np.ndarray,
    robot_T: np.ndarray,
    sensor_t: np.ndarray,
    sensor_T: np.ndarray,
    estimate_delay: bool,
    mount_guess: np.ndarray | None = None,
):
    """The calibration of a recording (runs in the worker process).  ``mount_guess``: the
    running config's sensor mount, where the registration methods start their coarse alignment."""
    from core.calibration.dispatch import motion_warnings, run_calibration
    from core.calibration.trajectory import PoseTrajectory

    robot = PoseTrajectory(robot_t, robot_T, "kinematic TCP")
    sensor = PoseTrajectory(sensor_t, sensor_T, "sensor")
    warnings = motion_warnings(robot, sensor)
    guess = mount_guess if method in ("hmm", "cpd", "icp") else None
    result = run_calibration(method, robot, sensor, estimate_delay=estimate_delay, mount_guess=guess)
    result.warnings.extend(w for w in warnings if w not in result.warnings)
    return result


def _worker(conn, recording: str) -> None:
    try:
        with np.load(recording) as f:
            args = (
                str(f["method"]),
                f["robot_t"],
                f["robot_T"],
                f["sensor_t"],
                f["sensor_T"],
                bool(f["estimate_delay"]),
                f["mount_guess"],
            )
        conn.send(("ok", solve_recording(*args)))
    except Exception as exc:  # the message goes back to the client through status
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class SolveJob(Protocol):
    def poll(self) -> tuple[str, Any] | None: ...  # ("ok", result) / ("error", message) once done
    def cancel(self) -> None: ...


class ProcessSolveJob:
    """One solve in a process of its own (``spawn``: nothing of io's threads or Zenoh session
    is inherited), its answer back through a pipe.  A plain Process rather than a pool: the
    io process can end it at shutdown (terminate) instead of waiting for a long solve."""

    def __init__(self, args: tuple) -> None:
        # The recording goes through a file: as a Process argument it would be pickled into
        # the child's start-up pipe, and a pipe fuller than its buffer blocks start() (and the
        # command, and the io loop behind the bus lock) until the child has imported itself.
        self._dir = tempfile.mkdtemp(prefix="hdlr-calibration-")
        recording = os.path.join(self._dir, "recording.npz")
        method, robot_t, robot_T, sensor_t, sensor_T, estimate_delay, mount_guess = args
        np.savez(
            recording,
            method=np.array(method),
            robot_t=robot_t,
            robot_T=robot_T,
            sensor_t=sensor_t,
            sensor_T=sensor_T,
            estimate_delay=np.array(bool(estimate_delay)),
            mount_guess=np.asarray(mount_guess, float),
        )
        ctx = multiprocessing.get_context("spawn")
        # the spawned solver inherits the environment: one BLAS thread, or OpenBLAS's threads
        # fight the gateway's processes for the cores and the solve takes many times longer
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._conn, child = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_worker, args=(child, recording), name="hdlr-calibration", daemon=True)
        try:
            self.process.start()
        except BaseException:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        child.close()
        self._answer: tuple[str, Any] | None = None

    def poll(self) -> tuple[str, Any] | None:
        if self._answer is None:
            # alive is checked first: a worker that sent its answer and exited is then still
            # seen to have answered by the pipe check below
            alive = self.process.is_alive()
            if self._conn.poll():
                try:
                    self._answer = self._conn.recv()
                except EOFError:
                    self._answer = ("error", "the calibration worker exited without an answer")
                self.process.join(timeout=1.0)
            elif not alive:
                self.process.join(timeout=0)
                self._answer = ("error", f"the calibration worker died (exit code {self.process.exitcode})")
            if self._answer is not None:
                shutil.rmtree(self._dir, ignore_errors=True)
        return self._answer

    def cancel(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=2.0)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(timeout=2.0)
        self._conn.close()
        shutil.rmtree(self._dir, ignore_errors=True)


def _pose(T: np.ndarray) -> dict[str, list[float]]:
    from core.se3 import pose_from_transform

    p, q = pose_from_transform(np.asarray(T, float))
    return {"position": [float(v) for v in p], "quaternion": [float(v) for v in q]}


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


class CalibrationService:
    """State machine of a live calibration; see the module docstring.

    ``slots``: source name -> its POSE_SAMPLE mailbox slot; ``apply_config(new_cfg)`` hands a
    config to the core and returns ``{"generation": ...}``; ``job_factory(args)`` starts a
    solve (a :class:`ProcessSolveJob` unless a test gives another).
    """

    def __init__(
        self,
        cfg,
        slots: dict[str, Any],
        apply_config: Callable[[Any], dict[str, Any]],
        job_factory: Callable[[tuple], SolveJob] = ProcessSolveJob,
        state_lock: Any = None,
    ) -> None:
        # The state lock is the one the io loop holds for on_telemetry/poll: the handlers
        # take it only for their short state changes, never across file I/O or a spawn.
        self._state = state_lock if state_lock is not None else contextlib.nullcontext()
        self.cfg = cfg
        self.slots = slots
        self.apply_config = apply_config
        self.job_factory = job_factory
        self.state = "idle"
        self.source: str | None = None
        self.job: SolveJob | None = None
        self.result = None
        self.error: str | None = None
        self.method: str | None = None
        self.applied: dict[str, Any] | None = None
        self._reset_recording()

    def _reset_recording(self) -> None:
        self.robot_t: list[int] = []
        self.robot_T: list[np.ndarray] = []
        self.sensor_t: list[int] = []
        self.sensor_T: list[np.ndarray] = []
        self._last_count: int | None = None
        self._start_ns: int | None = None
        self._deadline_ns: int | None = None
        self._next_robot_ns = 0

    def update_config(self, cfg) -> None:
        """A reloaded config (rates, output directory, sources) takes effect for the next start."""
        self.cfg = cfg

    # -- recording (called from the io loop under the bus lock) -----------------------
    def on_telemetry(self, recs: np.ndarray) -> None:
        if self.state != "recording" or len(recs) == 0:
            return
        period_ns = int(round(1e9 / self.cfg.calibration.robot_rate_hz))
        kin = recs["kinematic"]
        for i in np.flatnonzero(kin["valid"]):
            t = int(recs["t_ns"][i])
            if self._start_ns is None or t < self._start_ns or t < self._next_robot_ns:
                continue
            if self.robot_t and t <= self.robot_t[-1]:
                continue
            T = np.array(kin["T"][i], dtype=float)
            if not np.all(np.isfinite(T)):
                continue
            self.robot_t.append(t)
            self.robot_T.append(T)
            self._next_robot_ns = t + period_ns
        self._check_deadline(int(recs["t_ns"][-1]))

    def poll(self, now_ns: int) -> None:
        """Take the source's new sample, if any; end a recording at its deadline."""
        if self.state == "recording" and self.source is not None:
            from core.se3 import transform_from_pose

            rec = self.slots[self.source].read()[0]
            count = int(rec["count"])
            if count != self._last_count:
                self._last_count = count
                t = int(rec["t_ns"])
                if (
                    rec["valid"]
                    and count > 0
                    and self._start_ns is not None
                    and t >= self._start_ns
                    and (not self.sensor_t or t > self.sensor_t[-1])
                    and np.all(np.isfinite(rec["position"]))
                    and np.all(np.isfinite(rec["quaternion"]))
                    and np.linalg.norm(rec["quaternion"]) > 0.5
                ):
                    self.sensor_t.append(t)
                    self.sensor_T.append(
                        transform_from_pose(np.array(rec["position"], float), np.array(rec["quaternion"], float))
                    )
            self._check_deadline(now_ns)
        elif self.state == "solving":
            self._collect()

    def _check_deadline(self, now_ns: int) -> None:
        if self.state == "recording" and self._deadline_ns is not None and now_ns >= self._deadline_ns:
            self.state = "recorded"

    def _collect(self) -> None:
        if self.job is None:
            return
        answer = self.job.poll()
        if answer is None:
            return
        self.job = None
        kind, value = answer
        if kind == "ok":
            self.result, self.state, self.error = value, "done", None
        else:
            self.result, self.state, self.error = None, "failed", str(value)

    # -- commands -----------------------------------------------------------------------
    def cmd_start(self, args: CalibrationStartPayload) -> dict[str, Any]:
        with self._state:
            return self._start(args)

    def _start(self, args: CalibrationStartPayload) -> dict[str, Any]:
        if self.state in ("recording", "solving"):
            raise CommandError(f"refused: a calibration is already {self.state} (source {self.source}); stop it first")
        source = args.source
        if source not in self.cfg.sources or source not in self.slots:
            raise CommandError(f"source {source!r} is not configured (sources: {', '.join(self.cfg.sources)})")
        max_s = args.max_duration_s if args.max_duration_s is not None else self.cfg.calibration.max_duration_s
        self._reset_recording()
        now = time.monotonic_ns()
        self._start_ns = now
        self._deadline_ns = now + int(float(max_s) * 1e9)
        # The slot's current sample predates the start: only later counts are taken.
        self._last_count = int(self.slots[source].read()[0]["count"])
        self.source = source
        self.state = "recording"
        self.result, self.error, self.method, self.applied = None, None, None, None
        return self.status()

    def cmd_stop(self, args: CalibrationStopPayload) -> dict[str, Any]:
        with self._state:
            prepared = self._prepare_stop(args)
            if prepared is None:
                return self.status()
        try:
            # writing the recording and spawning the solver take tens of milliseconds: off the lock
            job = self.job_factory(prepared)
        except Exception as exc:
            with self._state:
                self.state, self.error = "failed", f"the solver did not start: {type(exc).__name__}: {exc}"
                return self.status()
        with self._state:
            self.job = job
            return self.status()

    def _prepare_stop(self, args: CalibrationStopPayload) -> tuple | None:
        """Under the state lock: check, copy the recording, mark solving; None: nothing to start."""
        if self.state in ("solving", "done", "failed", "applied"):
            self._collect()
            return None
        if self.state not in ("recording", "recorded"):
            raise CommandError("refused: no calibration is recording (send cmd/calibration/start first)")
        method = args.method or self.cfg.calibration.method
        estimate_delay = args.estimate_delay if args.estimate_delay is not None else method == "robust"
        if estimate_delay and method != "robust":
            raise CommandError(f"estimate_delay needs method 'robust', not {method!r}")
        n_min = self.cfg.calibration.min_poses
        if len(self.robot_t) < n_min or len(self.sensor_t) < n_min:
            have = f"{len(self.robot_t)} kinematic and {len(self.sensor_t)} {self.source} poses"
            raise CommandError(
                f"refused: too few poses recorded ({have}; at least {n_min} of each are needed); "
                "the recording goes on: keep moving the manipulator and stop again"
            )
        t0 = min(self.robot_t[0], self.sensor_t[0])
        args_tuple = (
            method,
            (np.asarray(self.robot_t) - t0) * 1e-9,
            np.stack(self.robot_T),
            (np.asarray(self.sensor_t) - t0) * 1e-9,
            np.stack(self.sensor_T),
            estimate_delay,
            self.cfg.sources[self.source].extrinsics.T_tcp_sensor.matrix(),
        )
        self.method = method
        self.state = "solving"  # the job is attached once it runs (poll waits for it meanwhile)
        return args_tuple

    def cmd_status(self, args: NoPayload) -> dict[str, Any]:
        with self._state:
            self._collect()
            return self.status()

    def cmd_apply(self, args: NoPayload) -> dict[str, Any]:
        with self._state:
            self._collect()
            result, source, cfg, state, error = self.result, self.source, self.cfg, self.state, self.error
        if result is None or source is None:
            raise CommandError(
                f"refused: no calibration result to apply (state {state}" + (f": {error}" if error else "") + ")"
            )
        from gateway.calibration.files import write_extrinsics
        from gateway.config import parse_config

        eps = result.epsilon_calib
        if not math.isfinite(eps):
            raise CommandError("refused: the result has no residuals, so no epsilon_calib")
        out_dir = Path(cfg.calibration.output_dir)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
            path = out_dir / f"{source}-{stamp}.yaml"
            write_extrinsics(path, result, KIND_OF_SOURCE[source])
        except OSError as exc:
            raise CommandError(f"cannot write the extrinsics into {out_dir}: {exc.strerror or exc}") from None
        data = cfg.model_dump(mode="json")
        data["sources"][source]["extrinsics"] = {
            "file": str(path),
            "T_base_world": _pose(result.T_base_world),
            "T_tcp_sensor": _pose(result.T_tcp_sensor),
            "epsilon_calib": float(eps),
        }
        try:
            new = parse_config(data, "<calibration>")
        except ValueError as exc:
            raise CommandError(f"the calibrated config does not validate: {exc}") from None
        answer = self.apply_config(new)
        with self._state:
            self.applied = {"generation": answer["generation"], "file": str(path)}
            self.state = "applied"
            return self.status()

    def status(self) -> dict[str, Any]:
        msg: dict[str, Any] = {
            "state": self.state,
            "source": self.source,
            "kind": KIND_OF_SOURCE.get(self.source) if self.source else None,
            "poses": {"kinematic": len(self.robot_t), "sensor": len(self.sensor_t)},
            "method": self.method,
        }
        if self.robot_t:
            msg["duration_s"] = (self.robot_t[-1] - self.robot_t[0]) * 1e-9
        if self.error:
            msg["error"] = self.error
        if self.result is not None:
            r = self.result
            msg["result"] = {
                "method": r.method,
                "residuals": {k: _finite_or_none(v) for k, v in r.residual_stats().items()},
                "epsilon_calib": _finite_or_none(r.epsilon_calib),
                "time_offset_s": float(r.time_offset_s),
                "T_tcp_sensor": _pose(r.T_tcp_sensor),
                "T_base_world": _pose(r.T_base_world),
                "converged": bool(r.converged),
                "warnings": list(r.warnings),
            }
        if self.applied is not None:
            msg.update(self.applied)
        return msg

    def close(self) -> None:
        if self.job is not None:
            self.job.cancel()
            self.job = None
