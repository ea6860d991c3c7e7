"""``replay --publish``: the replayed outputs on Zenoh under the recorded key root, with the
contract's messages at the configuration's rates, so the cabin UI and any client see the
replay as a live gateway (liveliness token included)."""

from __future__ import annotations

from typing import Any

from core.pipeline import Pipeline
from gateway.bus.messages import fused_pose_message, fusion_message, joints_message, pose_message
from gateway.bus.session import RateGate, ZenohBus
from gateway.config import GatewayConfig, parse_config
from gateway.recording.reader import Recording
from gateway.wiring import pipeline_params

POSE_KEYS = {"tcp/kinematic": "kinematic", "tcp/slam": "slam", "tcp/marker": "marker"}


class ReplayPublisher:
    def __init__(self, rec: Recording, override: GatewayConfig | None, connect: list[str], listen: list[str]) -> None:
        cfg = override or parse_config(rec.config(), "<recording>")
        z = cfg.zenoh.model_copy()
        if connect or listen:
            z = z.model_copy(update={"connect": list(connect), "listen": list(listen), "mode": "peer"})
        root = rec.key_root or cfg.key_root
        self.cfg = cfg
        self.names = cfg.joint_names
        self.sources = [s for s in POSE_KEYS.values() if s == "kinematic" or s in cfg.sources]
        self.fused = Pipeline(pipeline_params(cfg)).fused_names
        keys = ["joints", *POSE_KEYS, "tcp/fused", "fusion"]
        self.gates = {k: RateGate(cfg.rate_hz(k)) for k in keys}
        self.bus = ZenohBus(z, root)
        self.bus.open()

    def on_tick(self, r: Any, recorded: dict[str, Any]) -> None:
        t = int(r["t_ns"])
        if self.gates["joints"].due(t):
            self.bus.put("joints", joints_message(r, self.names))
        for key, src in POSE_KEYS.items():
            if src in self.sources and self.gates[key].due(t):
                self.bus.put(key, pose_message(r[src], src, t))
        if self.fused:
            if self.gates["tcp/fused"].due(t):
                self.bus.put("tcp/fused", fused_pose_message(r))
            if self.gates["fusion"].due(t):
                self.bus.put("fusion", fusion_message(r, self.fused))

    def close(self) -> None:
        self.bus.close()
