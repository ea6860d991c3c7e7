"""The distribution carries what a non-editable install needs."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.timeout(300)
def test_wheel_ships_the_default_config_and_the_console_script(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = tmp_path.glob("hdlr_gateway-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        entry_points = next(zf.read(n).decode() for n in names if n.endswith("entry_points.txt"))
        metadata = next(zf.read(n).decode() for n in names if n.endswith("METADATA"))
        shipped_default = zf.read("gateway/config_files/default.yaml").decode()
    assert "gateway/config_files/hiab033.yaml" in names
    # the cabin UI's page is served from the wheel: nothing fetched at run time
    for asset in ("index.html", "app.js", "style.css", "favicon.svg"):
        assert f"gateway/ui/static/{asset}" in names, asset
    assert shipped_default == (REPO / "config" / "default.yaml").read_text()
    for package in (
        "core",
        "core/fusion",
        "core/calibration",
        "gateway",
        "gateway/runtime",
        "gateway/ipc",
        "gateway/bus",
        "gateway/calibration",
        "gateway/cli",
        "gateway/tools",
        "gateway/ui",
        "drivers",
        "sim_drivers",
    ):
        assert f"{package}/__init__.py" in names, package
    assert not any(n.startswith("tests/") for n in names)
    assert "hdlr-gateway = gateway.cli:main" in entry_points
    assert "Requires-Python: >=3.11" in metadata
    for dep in (
        "numpy",
        "scipy",
        "pyyaml",
        "pydantic",
        "eclipse-zenoh",
        "python-can",
        "canopen",
        "pymodbus",
        "opencv-python-headless",
    ):
        assert f"Requires-Dist: {dep}" in metadata, dep
    for extra in ("test", "oak", "ads", "orbslam3"):
        assert f"Provides-Extra: {extra}" in metadata, extra


def test_bundled_default_config_is_found_without_the_source_tree(tmp_path):
    # Run from an unrelated directory: the config comes from the installed package.
    proc = subprocess.run(
        [sys.executable, "-m", "gateway.cli", "check-config"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "config_files/default.yaml: OK" in proc.stdout
