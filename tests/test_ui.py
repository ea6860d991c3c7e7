"""The cabin UI in a real browser (headless Chromium) against a running simulated gateway."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from harness import REPO, GatewayProcess, Probe, free_port, make_config
from ui_harness import ARTIFACTS, UiProcess, chromium_path

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

STARTUP_S = 90.0  # the gateway's five processes and the UI's import on a loaded 2-core machine
UP = {"MARKER_ONLY", "FUSED", "SLAM_ONLY"}


def _root(data: dict) -> str:
    return f"hdlr/{data['machine']}/{data['boom']}"


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ui")

    # health at 5 Hz: HALT reaches the page well inside the 1 s the test allows
    def mutate(d):
        d["zenoh"]["rates_hz"].update({"health": 5, "joints": 20})
        d["processes"]["startup_grace_ms"] = 60000  # imports on a loaded 2-core machine

    path, data = make_config(tmp, mutate)
    endpoint = data["zenoh"]["listen"][0]
    r = {"gw": GatewayProcess(path), "data": data, "path": path, "root": _root(data)}
    ui = probe = None
    try:
        # the UI first: it must find the gateway by itself whenever it comes up
        r["ui"] = ui = UiProcess(free_port(), endpoint, tmp / "ui.log")
        r["probe"] = probe = Probe(endpoint, _root(data), wait_s=STARTUP_S)
        yield r
    finally:
        if probe is not None:
            probe.close()
        if ui is not None:
            ui.close()
        r["gw"].close()  # the one running now (a test restarts it)


@pytest.fixture(scope="module")
def page(rig):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            pg = browser.new_page(viewport={"width": 1400, "height": 1100})
            pg.requested = []
            pg.on("request", lambda request: pg.requested.append(request.url))
            pg.goto(rig["ui"].url)
            yield pg
        finally:
            browser.close()


HALT_WATCH_JS = """() => { window.haltAt = null; window.faultAt = performance.now();
    const look = () => {
        const mode = document.getElementById('mode').textContent;
        const reasons = document.getElementById('halt-reasons').textContent;
        if (mode === 'HALT' && reasons.includes('no visual TCP source available'))
            window.haltAt = performance.now();
        else requestAnimationFrame(look);
    };
    requestAnimationFrame(look); }"""


def _mode(page) -> str:
    return page.inner_text("#mode").strip()


def _wait(predicate, timeout: float, what: str, page=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    extra = f"\nmode {_mode(page)!r}" if page is not None else ""
    raise AssertionError(f"timed out after {timeout} s waiting for {what}{extra}")


def test_page_shows_live_joints_and_the_mode(rig, page):
    _wait(lambda: _mode(page) in UP, STARTUP_S, "an operating mode on the page", page)
    first = page.locator(".joint-value").all_inner_texts()
    assert len(first) == len(rig["data"]["kinematics"]["joints"])
    # the scripted motion moves every joint; a second later the shown values differ
    _wait(lambda: page.locator(".joint-value").all_inner_texts() != first, 5.0, "the joint values to change")
    # pushed, not polled: the page counts the state messages it received
    n0 = int(page.get_attribute("body", "data-updates"))
    time.sleep(2.0)
    rate = (int(page.get_attribute("body", "data-updates")) - n0) / 2.0
    assert rate >= 10.0, f"{rate} updates/s"
    # the site overview, the drivers and the processes are there
    assert page.locator(f'#site tr[data-root="{rig["root"]}"]').count() == 1
    for driver in ("encoders", "valves", "marker", "slam"):
        _wait(lambda d=driver: page.locator(f'#drivers tr[data-driver="{d}"]').count() == 1, 10.0, f"driver {driver}")
    assert "core up" in page.inner_text("#processes")
    assert "lateness p50" in page.inner_text("#loop")
    # every TCP estimate and the sim truth are listed next to the drawing
    _wait(lambda: page.locator("#tcp [data-source=truth]").count() == 1, 5.0, "the sim truth")
    for src in ("kinematic", "marker", "slam"):
        assert page.locator(f"#tcp [data-source={src}]").count() == 1, src
    # without access control every user may command: the controls are shown
    _wait(lambda: page.is_visible("#controls"), 10.0, "the controls")
    # everything the page loaded came from the UI server itself
    assert page.requested and all(u.startswith(rig["ui"].url) for u in page.requested), page.requested
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    time.sleep(3.0)  # a few seconds of the fusion plot
    page.screenshot(path=str(ARTIFACTS / "ui.png"), full_page=True)
    assert (ARTIFACTS / "ui.png").stat().st_size > 10_000


def test_halt_and_its_reason_reach_the_page_within_a_second(rig, page):
    probe = rig["probe"]
    _wait(lambda: _mode(page) in UP, STARTUP_S, "an operating mode on the page", page)
    # timed in the page: from before the fault is sent to the first animation frame showing
    # HALT with its reason (the Python side's own round trips to the browser are slow here)
    page.evaluate(HALT_WATCH_JS)
    ok, answer = probe.query("sim/fault", {"stop_marker": True, "stop_camera": True})
    assert ok, answer
    try:
        page.wait_for_function("() => window.haltAt !== null", timeout=5_000)
        t_page = page.evaluate("() => (window.haltAt - window.faultAt) / 1000")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "ui-halt.png"), full_page=True)
        print(f"HALT with its reason on the page {t_page:.3f} s after the fault was sent")
        assert t_page < 1.0, t_page
        assert "mode-HALT" in page.get_attribute("#mode-banner", "class")
    finally:
        ok, answer = probe.query("sim/fault", {"stop_marker": False, "stop_camera": False})
        assert ok, answer
    _wait(lambda: _mode(page) in UP, 30.0, "recovery from HALT on the page", page)


def test_monitor_once_json(rig):
    endpoint = rig["data"]["zenoh"]["listen"][0]
    rig["probe"].wait_for(
        lambda: (rig["probe"].latest("health") or {}).get("mode") in UP, STARTUP_S, "an operating mode"
    )
    proc = subprocess.run(
        [sys.executable, "-m", "gateway.cli", "monitor", "--connect", endpoint, "--once", "--json", "--wait", "10"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    (g,) = [g for g in doc["gateways"] if g["root"] == rig["root"]]
    assert g["alive"] is True and g["mode"] in UP | {"HALT"}
    assert set(g["joints"]) == {j["name"] for j in rig["data"]["kinematics"]["joints"]}
    assert {"kinematic", "slam", "marker", "fused"} <= set(g["tcp"])
    assert len(g["tcp"]["kinematic"]["position"]) == 3
    assert {"encoders", "valves", "marker", "slam"} <= set(g["drivers"])
    assert g["drivers"]["valves"]["state"] in {"OK", "DEGRADED", "STARTING", "FAULT", "STOPPED"}
    assert g["loop"]["rate_hz"] == 1000 and "p99" in g["loop"]["lateness_us"]
    assert g["processes"]["core"]["alive"] is True
    # and the plain text summary names the same
    text = subprocess.run(
        [sys.executable, "-m", "gateway.cli", "monitor", "--connect", endpoint, "--once", "--wait", "10"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert text.returncode == 0, text.stderr
    assert rig["root"] in text.stdout and "tcp kinematic" in text.stdout and "loop 1000 Hz" in text.stdout


def test_monitor_once_without_a_gateway_says_so(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "gateway.cli", "monitor", "--connect", f"tcp/127.0.0.1:{free_port()}"]
        + ["--once", "--json", "--wait", "1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and json.loads(proc.stdout) == {"gateways": []}


def test_the_page_follows_a_gateway_restart(rig, page):
    _wait(lambda: _mode(page) in UP, STARTUP_S, "an operating mode on the page", page)
    rig["gw"].stop()
    _wait(lambda: _mode(page) == "GATEWAY GONE", 5.0, "the page to show the gateway gone", page)
    gw = GatewayProcess(rig["path"])
    rig["gw"] = gw
    _wait(lambda: _mode(page) in UP, STARTUP_S, "the restarted gateway's mode on the page", page)
    joints = page.locator(".joint-value").all_inner_texts()
    _wait(lambda: page.locator(".joint-value").all_inner_texts() != joints, 5.0, "live joints after the restart")


def test_monitor_redraws_in_place_on_a_terminal():
    import os
    import pty
    import select
    import signal

    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gateway.cli", "monitor", "--connect", f"tcp/127.0.0.1:{free_port()}"]
        + ["--interval", "0.1"],
        cwd=REPO,
        stdout=slave,
        stderr=subprocess.STDOUT,
    )
    os.close(slave)
    out = b""
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and out.count(b"\x1b[H") < 5:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                out += os.read(master, 65536)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        while True:
            ready, _, _ = select.select([master], [], [], 0.5)
            if not ready:
                break
            try:
                chunk = os.read(master, 65536)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        os.close(master)
    # the alternate screen, redrawn from the top left each time, restored at the end
    assert out.startswith(b"\x1b[?1049h"), out[:40]
    assert out.count(b"\x1b[H") >= 5
    assert b"no gateway seen yet" in out
    assert out.rstrip().endswith(b"\x1b[?1049l"), out[-40:]
