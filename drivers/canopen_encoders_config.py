"""Config of the ``canopen_encoders`` driver (``encoders.driver`` in the gateway's YAML).

Units: ms and s as the key names say, bit/s, CAN ids as integers (YAML accepts 0x181).
Per node, the scaling keys of ``drivers.cia406.EncoderScaling`` (counts_per_rev,
revolutions, counts_per_metre, measuring_range, wrap, zero_counts, direction, gear_ratio,
offset [rad or m], cylinder, speed_scale).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from drivers.base import DriverConfig, StrictModel
from drivers.cia406 import EncoderScaling


class BusConfig(StrictModel):
    interface: str = Field(default="socketcan", description="python-can interface name")
    channel: str = "can0"
    host: str | None = Field(default=None, description="socketcand: server address (default 127.0.0.1)")
    port: int | None = Field(default=None, ge=1, le=65535, description="socketcand: TCP port (default 29536)")
    bitrate: int | None = Field(default=None, gt=0, description="bit/s, for interfaces that set it")
    options: dict[str, Any] = Field(default_factory=dict, description="more keyword arguments for can.Bus")


class TpdoConfig(StrictModel):
    mode: Literal["event_timer", "sync"] = "event_timer"
    event_timer_ms: int = Field(default=1, ge=1, le=0xFFFF, description="0x1800 sub 5 in event_timer mode")
    sync_every: int = Field(default=1, ge=1, le=240, description="transmission type n: every n-th SYNC")
    speed: Literal["auto", "on", "off"] = Field(default="auto", description="map 0x6030 sub 1 (auto: if present)")
    number: int = Field(default=1, ge=1, le=512, description="TPDO number (1: 0x1800 / 0x1A00)")
    cob_id: int | None = Field(default=None, ge=0x001, le=0x7FF, description="default 0x180 + 0x100 (n-1) + node id")


class SyncConfig(StrictModel):
    producer: bool = False
    period_ms: float = Field(default=1.0, ge=0.1, le=65.0, description="the bus's SYNC period")
    cob_id: int = Field(default=0x80, ge=1, le=0x7FF)


class NodeConfig(EncoderScaling):
    joint: str
    node_id: int = Field(ge=1, le=127)
    eds: str | None = Field(default=None, description="EDS/DCF path; default: built-in CiA 406 dictionary")
    tpdo: TpdoConfig | None = Field(default=None, description="overrides the driver's tpdo block")


class CanopenEncodersConfig(DriverConfig):
    type: Literal["canopen_encoders"] = "canopen_encoders"
    bus: BusConfig = Field(default_factory=BusConfig)
    nodes: list[NodeConfig] = Field(min_length=1, max_length=8)
    tpdo: TpdoConfig = Field(default_factory=TpdoConfig)
    sync: SyncConfig = Field(default_factory=SyncConfig)
    heartbeat_ms: int = Field(default=100, ge=0, le=0xFFFF, description="0x1017; 0: no heartbeat, no consumer")
    heartbeat_timeout_ms: float = Field(default=300.0, gt=0)
    pdo_timeout_ms: float | None = Field(
        default=None, gt=0, description="default 5 nominal PDO periods, at least 10 ms"
    )
    bus_silence_ms: float | None = Field(default=None, gt=0, description="default heartbeat_timeout_ms")
    timestamps: Literal["bus", "receipt"] = Field(
        default="bus",
        description="bus: receipt time minus the frame's age by its bus timestamp (kernel / "
        "socketcand, wall clock of this host); receipt: time of the callback",
    )
    sdo_timeout_ms: float = Field(default=300.0, gt=0)
    check_device: bool = Field(default=True, description="device type 406 and resolution must match")
    emcy_invalidates: bool = Field(default=False, description="an active EMCY makes its joint invalid")
    reconnect_min_s: float = Field(default=0.5, gt=0)
    reconnect_max_s: float = Field(default=10.0, gt=0)
    monitor_period_ms: float = Field(default=5.0, gt=0, le=100)
    start_timeout_s: float = Field(default=10.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> CanopenEncodersConfig:
        for attr in ("node_id", "joint"):
            values = [getattr(n, attr) for n in self.nodes]
            dupes = sorted({v for v in values if values.count(v) > 1}, key=str)
            if dupes:
                raise ValueError(f"nodes: {attr} used more than once: {dupes}")
        if self.heartbeat_ms and self.heartbeat_timeout_ms <= self.heartbeat_ms:
            raise ValueError(
                f"heartbeat_timeout_ms ({self.heartbeat_timeout_ms}) must exceed heartbeat_ms ({self.heartbeat_ms})"
            )
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be at least reconnect_min_s")
        return self
