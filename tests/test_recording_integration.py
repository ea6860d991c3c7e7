"""Record 20 s of the embedded simulation, SIGKILL the whole gateway, then: the file
replays with the live outputs (tcp/* within 1e-9), exports TUM files that evo_ape reads,
and gives the report's tables and figures; cmd/recording/* answer on the way."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from gateway.recording.reader import read_recording
from tests.harness import REPO, GatewayProcess, Probe, make_config, shm_entries

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "gateway.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


def test_record_sigkill_replay_export_report(tmp_path):
    rec_dir = tmp_path / "rec"

    def mutate(d):
        d["recording"] = {"enabled": True, "directory": str(rec_dir)}

    path, data = make_config(tmp_path, mutate)
    root = f"hdlr/{data['machine']}/{data['boom']}"
    shm_before = shm_entries()
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], root)
        probe.wait_for(lambda: (probe.latest("health") or {}).get("mode") not in (None, "HALT"), 90, "a visual mode")
        ok, status = probe.query("cmd/recording/status")
        assert ok and status["state"] == "recording", status
        ok, refused = probe.query("cmd/recording/start", {"path": "../outside.mcap"})
        assert not ok and "outside the recording directory" in refused["error"]
        assert probe.latest("health")["recording"]["state"] == "recording"
        time.sleep(10)
        # a live reload: the core builds a new pipeline, and the replay must follow it exactly
        changed = yaml.safe_load(path.read_text())
        changed["sources"]["marker"]["max_deviation_m"] = 0.3
        other = tmp_path / "changed.yaml"
        other.write_text(yaml.safe_dump(changed))
        ok, reloaded = probe.query("cmd/config/reload", {"path": str(other)})
        assert ok and reloaded["generation"] == 1, reloaded
        # 10 s more after the reload, and at least 15000 ticks on disk (a loaded machine's core
        # skips periods it overran, so the count, not the time, is waited for)
        time.sleep(10)

        def flushed():
            ok, status = probe.query("cmd/recording/status")
            assert ok and status["state"] == "recording", status
            time.sleep(0.2)  # queries are rate-limited
            return status["flushed_tick"] > 15000

        probe.wait_for(flushed, 30, "15000 ticks flushed to the recording")
    finally:
        gw.kill_all()  # SIGKILL: supervisor, core, io, camera, sim at once
        if probe is not None:
            probe.close()
        gw.close()
        # a killed gateway leaves its segments behind: its own (named after the supervisor's pid)
        # and the simulation's; nobody else's, though other tests may create some meanwhile
        ours = {data["sim"]["shm_name"]} | {n for n in shm_entries() if n.startswith(f"hdlr-{gw.pid}-")}
        for name in ours - shm_before:
            try:
                os.unlink(f"/dev/shm/{name}")
            except FileNotFoundError:
                pass
    files = sorted(rec_dir.glob("*.mcap"))
    assert len(files) == 1
    rec = read_recording(files, topics={"/telemetry", "/commands", "/sim/truth/tcp"})
    assert rec.finished == [False]  # killed: no summary, read up to the last whole chunk
    ticks = [m["tick"] for m in rec.topic("/telemetry")]
    assert ticks[0] == 0 and ticks == list(range(len(ticks))) and len(ticks) > 15000
    commands = rec.topic("/commands")
    assert any(c["name"] == "recording/start" and not c["ok"] for c in commands)
    assert rec.topic("/sim/truth/tcp")

    out = tmp_path / "replay"
    r = _cli("replay", str(files[0]), "--as-fast-as-possible", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads(r.stdout)
    assert summary["equal"] and summary["compared_ticks"] == len(ticks) and not summary["gaps"]
    assert len(summary["config_changes"]) == 1  # generation 1 from the reload, replayed as the core ran it
    assert all(d <= 1e-9 for d in summary["max_abs_diff"].values()), summary
    assert (out / "replay.json").exists() and (out / "replay.mcap").exists()

    tum, csv_dir = tmp_path / "tum", tmp_path / "csv"
    r = _cli("export", str(files[0]), "--tum", str(tum), "--csv", str(csv_dir))
    assert r.returncode == 0, r.stderr
    for name in ("tcp_kinematic.tum", "tcp_fused.tum", "sensor_marker.tum", "truth_tcp.tum"):
        assert (tum / name).stat().st_size > 0, name
    assert (csv_dir / "telemetry.csv").read_text().count("\n") == len(ticks) + 1
    assert (csv_dir / "fusion.csv").exists()
    evo_ape = shutil.which("evo_ape") or str(Path(sys.executable).parent / "evo_ape")
    env = {**os.environ, "MPLBACKEND": "Agg", "HOME": str(tmp_path)}  # evo writes its settings under ~
    r = subprocess.run(
        [evo_ape, "tum", str(tum / "truth_tcp.tum"), str(tum / "tcp_kinematic.tum"), "--t_max_diff", "0.02"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    rmse = float(re.search(r"rmse\s+([0-9.eE+-]+)", r.stdout).group(1))  # m: the droop and DH errors
    assert 0.001 < rmse < 0.1, r.stdout

    report = tmp_path / "report"
    r = _cli("report", str(files[0]), "--out", str(report), "--reference", "truth")
    assert r.returncode == 0, r.stderr
    assert len(list(report.glob("*.png"))) >= 6
    table = (report / "errors.md").read_text()
    for source in ("kinematic", "slam", "marker", "fused"):
        assert f"| {source} |" in table
    assert (report / "errors.csv").read_text().startswith("source,samples,mean_x,max_x")
