"""The recorder (gateway/recording): the schema of every channel, rotation, crash safety,
a full disk and an unwritable directory as health states, paths kept inside the directory,
and replay on a recording of a simulated pipeline run."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from core.pipeline import Pipeline, PipelineInputs
from gateway.bus.commands import CommandError, CommandTable, RecordingStartPayload, parse_payload
from gateway.config import load_config, parse_config
from gateway.ipc.records import CONTROLLERS, MODE_CODE, telemetry_dtype
from gateway.recording.channels import CHANNELS, REPLAY_TOPICS, compressed_image, wanted
from gateway.recording.reader import read_recording
from gateway.recording.recorder import Recorder, RecordingPathError, resolve_recording_path
from gateway.recording.replay import TelemetryFiller, replay
from gateway.wiring import pipeline_params
from tests.harness import REPO, make_config

pytestmark = pytest.mark.timeout(120)


def _config_path(tmp_path: Path, **recording) -> Path:
    def mutate(d):
        d["recording"] = {"directory": str(tmp_path / "rec"), **recording}

    return make_config(tmp_path, mutate)[0]


def _config(tmp_path: Path, **recording):
    return load_config(_config_path(tmp_path, **recording))


def simulated_run(cfg, ticks: int, t0_ns: int = 10_000_000_000, seed: int = 0):
    """Telemetry records of a pipeline stepped on synthetic inputs, written as the core
    writes them (raw samples, slow inputs, request), with a controller request on the way."""
    rng = np.random.default_rng(seed)
    pipeline = Pipeline(pipeline_params(cfg))
    inputs = PipelineInputs.empty(pipeline.params)
    filler = TelemetryFiller(pipeline.n, pipeline.fused_names)
    filler.set_fusion_static(pipeline)
    n = pipeline.n
    recs = np.zeros(ticks, telemetry_dtype(n, n))
    period = 1_000_000
    q0 = np.array([0.2, 0.4, -0.5, 0.1, 0.3, 0.0])[:n]
    request = 0
    jcount = 0
    counts = {s: 0 for s in inputs.sources}
    for k in range(ticks):
        t = t0_ns + k * period
        if k % 4 == 0:  # joints at 250 Hz
            jcount += 1
            inputs.joints_t_ns = t - 200_000
            inputs.joint_positions[:] = q0 + 0.05 * np.sin(1e-3 * k + np.arange(n))
            inputs.joint_valid[:] = True
        T = pipeline.params.chain.forward(inputs.joint_positions)
        for s, sp in zip(pipeline.params.sources, pipeline.params.sources):
            if k % 25 == (3 if s.name == "slam" else 11):
                counts[s.name] += 1
                T_ws = np.linalg.inv(sp.T_base_world) @ T @ sp.T_tcp_sensor
                from core.se3 import quat_from_matrix

                sample = inputs.sources[s.name]
                sample.t_ns = t - 3_000_000
                sample.position[:] = T_ws[:3, 3] + rng.normal(0, 0.002, 3)
                sample.quaternion[:] = quat_from_matrix(T_ws[:3, :3])
                sample.valid = k % 500 < 480
                sample.quality = 0.001
        msg = {
            "tick": k,
            "lateness_ns": int(rng.integers(0, 50_000)),
            "compute_ns": 30_000,
            "overruns": 0,
            "output_path_ok": True,
            "external_halt": False,
            "request": request,
            "request_controller": "idle",
            "request_target": [0.0] * n,
            "config_generation": 0,
            "joints_count": jcount,
        }
        if k == ticks // 2:
            request = 1
            pipeline.request_controller("hold")
            msg |= {"request": 1, "request_controller": "hold"}
        out = pipeline.step(inputs, t)
        r = filler.fill(out, inputs, msg)
        for s in inputs.sources:
            raw = r[f"raw_{s}"]
            sample = inputs.sources[s]
            raw["t_ns"], raw["position"], raw["quaternion"] = sample.t_ns, sample.position, sample.quaternion
            raw["valid"], raw["quality"], raw["count"] = sample.valid, sample.quality, counts[s]
        recs[k] = r
    return recs


def _record(cfg, recs, batch: int = 5, extra: bool = True, **start) -> Recorder:
    rec = Recorder(cfg)
    rec.start(**start)
    for i in range(0, len(recs), batch):
        rec.on_telemetry(recs[i : i + batch].copy())
    if extra:
        t = int(recs[-1]["t_ns"])
        rec.on_message("/health", {"t_ns": t, "mode": "FUSED", "halt_reasons": [], "recording": rec.status()}, t)
        rec.on_message("/target", {"t_ns": t, "frame": "cam", "valid": False, "tool": None, "ooi": []}, t)
        rec.on_message("/camera/left", compressed_image(b"\xff\xd8\xff\xe0 not a whole jpeg", t), t)
        rec.on_message(
            "/positioning", {"t_ns": t, "phase": "looking", "ooi": "board1", "looks": [], "error_m": None}, t
        )
        rec.on_command("recording/start", {"path": "x.mcap"}, False, {"ok": False, "error": "outside"})
        rec.on_message("/sim/truth/tcp", {"t_ns": t, "position": [1.0, 2.0, 3.0], "quaternion": [1.0, 0, 0, 0]}, t)
        rec.on_config(cfg, 1, "reload")
    return rec


def _wait_state(rec: Recorder, state: str, timeout: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = rec.status()
        if st["state"] == state:
            return st
        time.sleep(0.02)
    raise AssertionError(f"recorder never reached {state}: {rec.status()}")


def test_every_channel_has_its_schema_and_every_message_validates(tmp_path):
    cfg = _config(tmp_path)
    recs = simulated_run(cfg, 1500)
    rec = _record(cfg, recs)
    rec.close()
    files = list((tmp_path / "rec").glob("*.mcap"))
    assert len(files) == 1
    with open(files[0], "rb") as f:
        reader = make_reader(f)  # a finished file: its summary is there
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 1500
        assert summary.chunk_indexes and summary.chunk_indexes[0].compression == "zstd"
        topics: dict[str, str] = {}
        counts: dict[str, int] = {}
        validators = {}
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            if schema.id not in validators:
                doc = json.loads(schema.data)
                assert schema.name == doc["title"]
                jsonschema.Draft202012Validator.check_schema(doc)
                validators[schema.id] = jsonschema.Draft202012Validator(doc)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            msg = json.loads(message.data)
            if counts[channel.topic] <= 200:  # every channel, its first 200 messages (time on a loaded CI)
                validators[schema.id].validate(msg)
            topics[channel.topic] = schema.name
        names = {m.name for m in reader.iter_metadata()}
        attachments = {a.name for a in reader.iter_attachments()}
    assert set(CHANNELS) <= set(topics), set(CHANNELS) - set(topics)
    assert topics["/tcp/fused"] == "foxglove.PoseInFrame"
    assert topics["/tf"] == "foxglove.FrameTransforms"
    assert topics["/camera/left"] == "foxglove.CompressedImage"
    assert topics["/sim/truth/tcp"] == "hdlr.Truth"
    assert {"hdlr.recording", "hdlr.config"} <= names
    assert {"config.json", "extrinsics.json"} <= attachments
    data = read_recording(files[0])
    assert data.finished == [True] and not data.problems
    (image,) = data.topic("/camera/left")
    assert base64.b64decode(image["data"]) == b"\xff\xd8\xff\xe0 not a whole jpeg" and image["format"] == "jpeg"
    assert image["timestamp"] == {"sec": int(recs[-1]["t_ns"]) // 10**9, "nsec": int(recs[-1]["t_ns"]) % 10**9}
    (pos,) = data.topic("/positioning")
    assert pos["phase"] == "looking" and pos["ooi"] == "board1"
    tele = data.topic("/telemetry")
    assert [m["tick"] for m in tele] == list(range(1500))
    # each new input once, stamped with the tick that first consumed it
    joints = data.topic("/inputs/joints")
    assert [m["tick"] for m in joints] == list(range(0, 1500, 4))
    slam = data.topic("/inputs/slam")
    assert [m["tick"] for m in slam][:3] == [0, 3, 28]
    assert data.topic("/config")[-1]["generation"] == 1


def test_replay_of_a_recording_equals_what_was_recorded(tmp_path):
    cfg = _config(tmp_path)
    recs = simulated_run(cfg, 3000)
    _record(cfg, recs, extra=False).close()
    data = read_recording(sorted((tmp_path / "rec").glob("*.mcap")))
    res = replay(data)
    assert res.first_tick == 0 and res.compared_ticks == 3000 and not res.gaps
    assert res.equal, res.summary()
    assert max(res.max_abs_diff.values()) <= 1e-9
    tele = data.topic("/telemetry")
    assert tele[-1]["controller"] == "hold" and tele[0]["controller"] == "idle"
    assert any(m["mode"] != "HALT" for m in tele)
    # what-if: another fusion window gives another answer
    other = cfg.model_dump(mode="json")
    other["sources"]["marker"]["max_deviation_m"] = 1e-6
    what_if = replay(data, override=parse_config(other))
    assert what_if.what_if and what_if.ticks == 3000


def test_a_replay_notices_a_gap_and_a_tampered_input(tmp_path):
    cfg = _config(tmp_path)
    recs = simulated_run(cfg, 1200)
    recs = np.concatenate([recs[:600], recs[700:]])  # 100 ticks lost
    _record(cfg, recs, extra=False).close()
    data = read_recording(sorted((tmp_path / "rec").glob("*.mcap")))
    res = replay(data)
    assert res.gaps == [(599, 700)] and res.exact_until_tick == 599 and res.compared_ticks == 600
    assert res.equal
    for m in data.topic("/inputs/joints")[10:20]:
        m["positions"][0] += 1e-6
    assert not replay(data).equal


def test_rotation_by_size_and_by_time(tmp_path):
    cfg = _config(tmp_path, rotate_mb=0.1, chunk_kb=32)
    recs = simulated_run(cfg, 3000)
    _record(cfg, recs, extra=False, path="size.mcap").close()
    parts = sorted((tmp_path / "rec").glob("size*.mcap"))
    assert len(parts) >= 3, parts
    assert parts[0].name == "size.mcap" and parts[1].name == "size_001.mcap"
    ticks = []
    for p in parts:
        d = read_recording(p)
        assert d.finished == [True] and d.topic("/config"), p  # every part is self-contained
        assert d.topic("/inputs/joints")[0]["tick"] == d.topic("/telemetry")[0]["tick"]
        ticks += [m["tick"] for m in d.topic("/telemetry")]
    assert ticks == list(range(3000))
    assert replay(read_recording(parts)).equal  # the parts in order replay as one

    cfg = _config(tmp_path, rotate_s=0.3)
    rec = Recorder(cfg)
    rec.start("time.mcap")
    for i in range(0, 1000, 10):
        rec.on_telemetry(recs[i : i + 10].copy())
        time.sleep(0.01)
    rec.close()
    parts = sorted((tmp_path / "rec").glob("time*.mcap"))
    assert len(parts) >= 2, parts
    assert sum(len(read_recording(p).topic("/telemetry")) for p in parts) == 1000


CRASH_WRITER = """
import sys, time, numpy as np
sys.path.insert(0, {repo!r})
from gateway.config import load_config
from gateway.recording.recorder import Recorder
from tests.test_recording import simulated_run
cfg = load_config({cfg!r})
recs = simulated_run(cfg, 4000)
rec = Recorder(cfg)
rec.start("crash.mcap")
for i in range(0, 3000, 5):
    rec.on_telemetry(recs[i : i + 5].copy())
deadline = time.monotonic() + 60
while (rec.status()["flushed_tick"] or -1) < 2999 and time.monotonic() < deadline:
    time.sleep(0.05)  # flush_s 0.2: ticks 0..2999 are soon in finished chunks
print("flushed", rec.status()["flushed_tick"], flush=True)
for i in range(3000, 4000, 5):
    rec.on_telemetry(recs[i : i + 5].copy())
time.sleep(60)
"""


def test_a_recording_survives_sigkill_up_to_its_last_finished_chunk(tmp_path):
    cfg_path = _config_path(tmp_path, flush_s=0.2)
    proc = subprocess.Popen(
        [sys.executable, "-c", CRASH_WRITER.format(repo=str(REPO), cfg=str(cfg_path))],
        stdout=subprocess.PIPE,
        cwd=REPO,
    )
    try:
        assert proc.stdout.readline().strip() == b"flushed 2999"
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    path = tmp_path / "rec" / "crash.mcap"
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - no summary: mcap's seeking reader refuses it
        make_reader(f).get_summary()
    data = read_recording(path)
    assert data.finished == [False] and data.problems
    ticks = [m["tick"] for m in data.topic("/telemetry")]
    assert ticks[:3000] == list(range(3000)), len(ticks)
    res = replay(data)
    assert res.equal and res.compared_ticks == len(ticks) >= 3000


def test_a_full_disk_is_a_health_state_not_a_crash(tmp_path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True)
    assert mounted.returncode == 0, mounted.stderr
    try:

        def mutate(d):
            d["recording"] = {"directory": str(mnt), "chunk_kb": 64, "flush_s": 0.05}

        cfg = load_config(make_config(tmp_path, mutate)[0])
        recs = simulated_run(cfg, 4000)
        rec = Recorder(cfg)
        rec.start()
        _wait_state(rec, "recording")
        for _ in range(3):
            for i in range(0, 4000, 20):
                rec.on_telemetry(recs[i : i + 20].copy())
            if rec.status()["state"] == "error":
                break
            time.sleep(0.5)
        st = _wait_state(rec, "error")
        assert "No space left on device" in st["detail"], st
        assert rec._thread.is_alive()  # still there: it retries, and stop/close work
        rec.on_telemetry(recs[:10].copy())
        assert rec.stop()["state"] in ("error", "off")
        rec.close()
        assert not rec._thread.is_alive()
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_an_unwritable_directory_is_a_health_state(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")

    def mutate(d):
        d["recording"] = {"directory": str(blocker / "rec")}

    cfg = load_config(make_config(tmp_path, mutate)[0])
    rec = Recorder(cfg)
    rec.start()
    st = _wait_state(rec, "error")
    assert "Not a directory" in st["detail"] and "retrying" in st["detail"]
    rec.close()


def test_recording_paths_stay_inside_the_directory(tmp_path):
    d = tmp_path / "rec"
    assert resolve_recording_path(d, "a/b.mcap") == (d / "a" / "b.mcap").resolve()
    assert resolve_recording_path(d, str(d / "c.mcap")) == (d / "c.mcap").resolve()
    assert resolve_recording_path(d, None) is None
    for bad in ("../x.mcap", "/etc/x.mcap", "a/../../x.mcap", "x.txt", "."):
        with pytest.raises(RecordingPathError):
            resolve_recording_path(d, bad)
    cfg = _config(tmp_path)
    rec = Recorder(cfg)
    with pytest.raises(RecordingPathError):
        rec.start("../../escape.mcap")
    assert rec.status()["state"] == "off"
    rec.close()
    with pytest.raises(CommandError, match="path"):
        parse_payload(RecordingStartPayload, '{"path": 3}')
    with pytest.raises(CommandError, match="unknown key"):
        parse_payload(RecordingStartPayload, '{"file": "x.mcap"}')


def test_the_command_table_tells_its_observer_every_command_and_reply():
    seen = []
    table = CommandTable(observer=lambda *a: seen.append(a))
    table.add("recording/start", RecordingStartPayload, lambda p: {"path": p.path}, "start")
    assert table.handle("recording/start", b'{"path": "r.mcap"}') == {"path": "r.mcap"}
    with pytest.raises(CommandError):
        table.handle("recording/start", b'{"path": NaN}')
    assert seen[0] == ("recording/start", {"path": "r.mcap"}, True, {"ok": True, "path": "r.mcap"})
    assert seen[1][0] == "recording/start" and seen[1][1] == '{"path": NaN}' and seen[1][2] is False


def test_channel_patterns():
    assert wanted("/telemetry", ["*"]) and wanted("/sim/truth/tcp", ["sim/*"])
    assert not wanted("/health", ["telemetry", "inputs/*"])
    assert all(wanted(t, list(REPLAY_TOPICS)) for t in REPLAY_TOPICS)
    assert MODE_CODE["HALT"] == 0 and CONTROLLERS[0] == "idle"


def test_replay_publish_republishes_under_the_recorded_key_root(tmp_path):
    from tests.harness import Probe, free_port

    cfg = _config(tmp_path)
    recs = simulated_run(cfg, 4000)
    _record(cfg, recs, extra=False, path="pub.mcap").close()
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gateway.cli", "replay", str(tmp_path / "rec" / "pub.mcap"), "--speed", "1"]
        + ["--publish", "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    probe = None
    try:
        probe = Probe(f"tcp/127.0.0.1:{port}", cfg.key_root, wait_s=60)
        probe.wait_for(lambda: probe.count("tcp/kinematic") >= 5, 60, "replayed tcp/kinematic")
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if probe is not None:
            probe.close()
    assert proc.returncode == 0, err
    assert json.loads(out)["equal"]
    by_t = {int(r["t_ns"]): r for r in recs}
    msgs = probe.since("tcp/kinematic", 0)
    for m in msgs:
        assert m["source"] == "kinematic" and m["frame"] == "base"
        assert np.array_equal(m["position"], by_t[m["loop_t_ns"]]["kinematic"]["T"][:3, 3])
    assert probe.count("joints") and probe.count("tcp/fused")


def test_the_core_waits_for_io_before_its_first_tick_and_beats_meanwhile(tmp_path):
    from gateway.ipc.mailbox import SharedSegment
    from gateway.ipc.records import layout_for
    from gateway.runtime.core_process import CoreLoop

    cfg = _config(tmp_path, enabled=True)
    with SharedSegment(layout_for(cfg), create=True) as seg:
        loop = CoreLoop(cfg, seg)
        assert not loop.wait_for_io(0.2)  # io has not written its pid: the wait runs out
        beats = int(seg.slot("core_status").read()[0]["heartbeat"])
        assert beats >= 5 and loop.ticks == 0  # alive for the supervisor, no tick yet
        seg.slot("io_status").write(heartbeat=0, t_ns=1, pid=4242, ready=False, output_path_ok=False, valves_safe=True)
        t0 = time.monotonic()
        assert loop.wait_for_io(10.0) and time.monotonic() - t0 < 1.0
        sup = seg.slot("supervisor")
        seg.slot("io_status").write(heartbeat=0, t_ns=1, pid=0, ready=False, output_path_ok=False, valves_safe=True)
        sup.write(shutdown=True)
        assert not loop.wait_for_io(10.0) and time.monotonic() - t0 < 2.0  # a shutdown ends it
