"""What several commands share: loading the config they are pointed at."""

from __future__ import annotations

from pathlib import Path

from gateway.config import GatewayConfig, default_config_path, load_config


def load(path: str | None) -> tuple[GatewayConfig, str]:
    """The config at ``path`` (default: the bundled default.yaml) and the path it came from."""
    cfg_path = Path(path) if path else default_config_path()
    return load_config(cfg_path), str(cfg_path)
