"""Config of the simulated CAN encoders (the ``sim.can`` section); imports neither canopen nor python-can.

Per node, the scaling keys of ``drivers.cia406.EncoderScaling`` -- the same numbers as the
driver's ``encoders.driver.nodes`` (one YAML anchor can serve both lists).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from drivers.base import StrictModel
from drivers.cia406 import EncoderScaling


class SimNodeConfig(EncoderScaling):
    """One simulated encoder: its joint, node id, dictionary and the scaling it measures with."""

    joint: str
    node_id: int = Field(ge=1, le=127)
    eds: str | None = Field(default=None, description="EDS/DCF file of the node; default: the built-in CiA 406 one")
    speed: bool = Field(default=True, description="built-in dictionary: has the speed value 0x6030")
    heartbeat_ms: int = Field(default=0, ge=0, le=0xFFFF, description="power-on value of 0x1017")
    speed_gate_ms: float = Field(default=10.0, gt=0, le=1000)
    phase_ms: float | None = Field(default=None, ge=0, description="event-timer phase; default random (seeded)")


class SimCanConfig(StrictModel):
    host: Literal["127.0.0.1"] = "127.0.0.1"
    port: int = Field(default=29536, ge=0, le=65535)
    channel: str = Field(default="can0", pattern=r"^[A-Za-z0-9_.-]{1,15}$")
    nodes: list[SimNodeConfig] = Field(min_length=1, max_length=8)
    seed: int = 0

    @field_validator("nodes")
    @classmethod
    def _unique(cls, nodes: list[SimNodeConfig]) -> list[SimNodeConfig]:
        for attr in ("node_id", "joint"):
            values = [getattr(n, attr) for n in nodes]
            dupes = sorted({v for v in values if values.count(v) > 1}, key=str)
            if dupes:
                raise ValueError(f"{attr} used by more than one node: {dupes}")
        return nodes
