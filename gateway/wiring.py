"""From the validated config to the objects of ``core`` (which know nothing of YAML)."""

from __future__ import annotations

import math
from typing import Any

from core.fusion import FusionParams, Prefilter
from core.pipeline import ControllerParams, PipelineParams, SourceParams
from gateway.config import FusionConfig, GatewayConfig, SourceName

SOURCE_ORDER: tuple[SourceName, ...] = ("slam", "marker")


def source_names(cfg: GatewayConfig) -> tuple[SourceName, ...]:
    return tuple(name for name in SOURCE_ORDER if name in cfg.sources)


def pipeline_params(cfg: GatewayConfig) -> PipelineParams:
    sources = []
    for name in source_names(cfg):
        src = cfg.sources[name]
        sources.append(
            SourceParams(
                name=name,
                timeout_ns=int(src.timeout_ms * 1e6),
                max_deviation_m=src.max_deviation_m,
                T_base_world=src.extrinsics.T_base_world.matrix(),
                T_tcp_sensor=src.extrinsics.T_tcp_sensor.matrix(),
                max_quality=src.max_quality,
                epsilon_calib=src.extrinsics.epsilon_calib,
                prefilter=prefilter(cfg.pipeline.fusion, name),
                hold_ns=int(src.hold_ms * 1e6),
                recover_ns=int(src.recover_ms * 1e6),
            )
        )
    preferred = (cfg.pipeline.preferred_source,) + tuple(
        n for n in SOURCE_ORDER if n != cfg.pipeline.preferred_source and n in cfg.sources
    )
    c = cfg.pipeline.controller
    return PipelineParams(
        chain=cfg.kinematics.chain(),
        encoder_timeout_ns=int(cfg.encoders.timeout_ms * 1e6),
        sources=tuple(sources),
        preferred=tuple(n for n in preferred if n in cfg.sources),
        controller=ControllerParams(
            kp=c.kp,
            max_command=c.max_command,
            deadband_compensation=tuple(c.deadband_compensation)
            if isinstance(c.deadband_compensation, list)
            else c.deadband_compensation,
            goto_tolerance=c.goto_tolerance,
            law=c.law,
            time_constant_s=c.time_constant_s,
            feedforward=tuple(c.feedforward) if isinstance(c.feedforward, list) else c.feedforward,
            rate_limit_per_s=c.rate_limit_per_s,
            max_speed=tuple(c.max_speed) if isinstance(c.max_speed, list) else c.max_speed,
            max_accel=tuple(c.max_accel) if isinstance(c.max_accel, list) else c.max_accel,
            stall_min_command=c.stall_min_command,
            stall_timeout_s=None if c.stall_timeout_ms is None else c.stall_timeout_ms / 1000.0,
            stall_min_motion=c.stall_min_motion,
        ),
        fusion=fusion_params(cfg.pipeline.fusion, cfg.loop.rate_hz),
    )


def prefilter(f: FusionConfig, name: str) -> Prefilter | None:
    pf = f.prefilter.get(name)  # type: ignore[call-overload]
    return None if pf is None else Prefilter(alpha=pf.alpha, position=pf.position, orientation=pf.orientation)


def fusion_params(f: FusionConfig, rate_hz: float) -> FusionParams:
    """``pipeline.fusion`` as core parameters; Ts (Table 1) is the loop period."""
    return FusionParams(
        orientation=f.orientation,
        N_min=f.N_min,
        N_max=f.N_max,
        k_N=f.k_N,
        k_epsilon=f.k_epsilon,
        t1=f.t1,
        t2=f.t2,
        Ts=1.0 / rate_hz,
        smoothing=f.smoothing,
        epsilon_calib_orientation=math.radians(f.epsilon_calib_orientation_deg),
        gate=f.gate.enabled,
        gate_probability=f.gate.probability,
        gate_max_consecutive=f.gate.max_consecutive,
        gate_floor_m=f.gate.floor_m,
        gate_floor_rad=math.radians(f.gate.floor_deg),
        noise_min_samples=f.noise_min_samples,
    )


RESTART_ONLY_KEYS = (
    "machine",
    "boom",
    "loop",
    "processes",
    "kinematics",
    "sim",
    "zenoh.mode",
    "zenoh.listen",
    "zenoh.connect",
    "zenoh.multicast_scouting",
    "zenoh.settings",  # the session is opened once: auth, TLS, access control
    "commands",  # the command limits: a reload must not widen them
    "calibration.output_dir",  # where a command may write
    "log_level",  # set once per process at start
    "encoders.driver",
    "valves.driver",
)


def restart_only_changes(old: GatewayConfig, new: GatewayConfig) -> list[str]:
    """Keys whose change needs a restart; a live reload refuses them rather than half-apply."""
    changed = []
    a, b = old.model_dump(mode="json"), new.model_dump(mode="json")
    for key in RESTART_ONLY_KEYS:
        va: Any = a
        vb: Any = b
        for part in key.split("."):
            va = va.get(part) if isinstance(va, dict) else None
            vb = vb.get(part) if isinstance(vb, dict) else None
        if va != vb:
            changed.append(key)
    if set(a["sources"]) != set(b["sources"]):
        changed.append("sources (set of sources)")
    else:
        for name in a["sources"]:
            if a["sources"][name]["driver"] != b["sources"][name]["driver"]:
                changed.append(f"sources.{name}.driver")
    return changed
