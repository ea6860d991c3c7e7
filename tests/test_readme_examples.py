"""The configuration examples in README.md validate against the schema they document."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from drivers.stereo_vo import StereoVoConfig

README = Path(__file__).resolve().parents[1] / "README.md"


def _yaml_blocks() -> list[dict]:
    return [yaml.safe_load(b) for b in re.findall(r"```yaml\n(.*?)```", README.read_text(), re.S)]


def test_the_camera_example_is_a_valid_stereo_vo_block():
    blocks = [b for b in _yaml_blocks() if isinstance(b, dict) and "sources" in b]
    assert blocks, "README has no sources: example"
    driver = blocks[0]["sources"]["slam"]["driver"]
    cfg = StereoVoConfig.model_validate(driver)
    assert cfg.camera["type"] == "oakd" and cfg.camera_config.fps == 30
    assert cfg.backend["type"] == "orbslam3" and cfg.backend_config.vocabulary
    assert cfg.static_mask is not None and cfg.markers is not None


def test_ci_runs_exactly_the_readme_test_command():
    ci = (README.parent / ".ci" / "run").read_text().strip().splitlines()[-1]
    commands = re.findall(r"```sh\n(.*?)\n```", README.read_text(), re.S)
    test_command = next(c for c in commands if "pytest" in c)
    assert ci == test_command
    assert "ruff check" in ci and "ruff format --check" in ci and "mypy" in ci
