"""A site: the example router (config/site/router.json5, access control on) and three simulated
machines m1, m2, m3 on loopback, watched by one cabin UI logged in as the read-only viewer."""

from __future__ import annotations

import time

import pytest
import yaml
from harness import REPO, GatewayProcess, free_port, wait_for_port
from ui_harness import ARTIFACTS, Command, UiProcess, chromium_path

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]

SITE = REPO / "config" / "site"
STARTUP_S = 300.0  # three gateways (twelve processes), a router, a UI and a browser on two shared cores
MACHINES = ("m1", "m2", "m3")
# the site overview's rows as {machine: [data-alive, the mode shown]}
ROWS_JS = """() => Object.fromEntries([...document.querySelectorAll('#site tbody tr')].map(tr =>
    [tr.dataset.root.split('/')[1], [tr.dataset.alive, tr.querySelector('.site-mode').textContent]]))"""


def site_config(tmp_path, machine: str, router: str):
    """config/site/<machine>.yaml pointed at this test's router, with its own simulation
    segment.  m1 ships with the full protocol simulation; here it runs light like m2 and m3
    (the mock drivers), or three gateways would not fit a 2-core CI machine."""
    data = yaml.safe_load((SITE / f"{machine}.yaml").read_text())
    if machine == "m1":
        light = yaml.safe_load((SITE / "m2.yaml").read_text())
        for key in ("loop", "processes", "encoders", "sources", "valves"):
            data[key] = light[key]
        data["zenoh"]["rates_hz"] = light["zenoh"]["rates_hz"]
        data["sim"] = {**light["sim"], "shm_name": "hdlr-sim-m1"}
    assert data["zenoh"]["multicast_scouting"] is False and data["zenoh"]["listen"] == []
    data["zenoh"]["connect"] = [router]
    data["sim"]["shm_name"] = f"hdlr-test-site-{machine}-{free_port()}"
    path = tmp_path / f"{machine}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("site")
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = Command(
        ["router", "--zenoh-config", str(SITE / "router.json5"), "--listen", router_ep], tmp / "router.log"
    )
    gateways: dict[str, GatewayProcess] = {}
    ui = None
    try:
        wait_for_port(router_ep, 60.0)
        paths = {m: site_config(tmp, m, router_ep) for m in MACHINES}
        ui = UiProcess(free_port(), router_ep, tmp / "ui.log", zenoh_config=SITE / "viewer.json5")
        # one after the other: three gateways importing numpy and scipy at once on two loaded
        # cores can miss the supervisor's 15 s start-up grace
        for m in MACHINES:
            gateways[m] = GatewayProcess(paths[m])
            ui.wait_site(lambda gs, m=m: _up(gs, m, gateways[m]), STARTUP_S, f"{m} alive with a mode")
        yield {"router": router, "gateways": gateways, "paths": paths, "ui": ui, "tmp": tmp}
    finally:
        if ui is not None:
            ui.close()
        for gw in gateways.values():
            gw.close()
        router.close()


def _by_machine(gateways: list[dict]) -> dict[str, dict]:
    return {g["machine"]: g for g in gateways}


def _up(gateways: list[dict], machine: str, process: GatewayProcess | None = None) -> bool:
    if process is not None and process.proc.poll() is not None:
        raise AssertionError(f"{machine} exited with {process.proc.returncode}:\n{process.log()[-3000:]}")
    g = _by_machine(gateways).get(machine)
    return bool(g and g["alive"] and g["mode"])


def test_one_ui_sees_every_machine_and_follows_one_going_and_coming_back(site):
    ui = site["ui"]

    ui.wait_site(lambda gs: all(_up(gs, m) for m in MACHINES), STARTUP_S, "m1, m2, m3 alive with a mode")
    assert "access control on" in site["router"].log()

    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(ui.url)

            def rows():
                # one round trip to the browser: on a loaded machine each costs a lot
                return {m: tuple(v) for m, v in page.evaluate(ROWS_JS).items()}

            def all_shown(shown: dict) -> bool:
                # every machine's row (none yet before the page's first site message), alive, with a mode
                return set(shown) == set(MACHINES) and all(
                    r[0] == "true" and r[1] in {"FUSED", "SLAM_ONLY", "MARKER_ONLY", "HALT"} for r in shown.values()
                )

            deadline = time.monotonic() + 60  # three gateways and a browser on two cores
            while time.monotonic() < deadline and not all_shown(rows()):
                time.sleep(0.2)
            shown = rows()
            assert set(shown) == set(MACHINES), shown
            for m, (alive, mode) in shown.items():
                assert alive == "true" and mode in {"FUSED", "SLAM_ONLY", "MARKER_ONLY", "HALT"}, (m, alive, mode)
            # the viewer may not command: no controls, on any machine
            ui.wait_site(
                lambda gs: all(g["can_command"] is False for g in gs if g["alive"]), 30, "command access probed"
            )
            assert not page.is_visible("#controls")
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "ui-site.png"), full_page=True)

            # m2 stops: gone from the overview within 2 s
            # (timed in the page itself: the first animation frame that shows m2 gone)
            page.evaluate(
                """() => { window.goneAt = null; window.stopAt = performance.now();
                    const look = () => { const tr = document.querySelector('#site tr[data-root="hdlr/m2/boom1"]');
                        if (tr && tr.dataset.alive === 'false') window.goneAt = performance.now();
                        else requestAnimationFrame(look); };
                    requestAnimationFrame(look); }"""
            )
            t0 = time.monotonic()
            site["gateways"]["m2"].proc.send_signal(15)
            ui.wait_site(lambda gs: not _by_machine(gs)["m2"]["alive"], 10, "m2 gone")
            t_gone_api = time.monotonic() - t0
            page.wait_for_function("() => window.goneAt !== null", timeout=10_000)
            t_gone_page = page.evaluate("() => (window.goneAt - window.stopAt) / 1000")
            print(f"m2 gone: UI server after {t_gone_api:.2f} s, page after {t_gone_page:.2f} s")
            assert t_gone_page < 2.0, t_gone_page
            assert rows()["m2"][1] == "GONE"
            others = _by_machine(ui.site())
            assert others["m1"]["alive"] and others["m3"]["alive"]
            assert site["gateways"]["m2"].proc.wait(timeout=30) == 0

            # m2 starts again: back with its mode
            m2 = site["gateways"]["m2"] = GatewayProcess(site["paths"]["m2"])
            ui.wait_site(lambda gs: _up(gs, "m2", m2), STARTUP_S, "m2 back with a mode")
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and rows()["m2"][0] != "true":
                time.sleep(0.05)
            assert rows()["m2"][0] == "true"
            # and the page switches to it
            page.locator('#site tr[data-root="hdlr/m2/boom1"] button').click()
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and page.inner_text("#machine-name") != "m2 / boom1":
                time.sleep(0.05)
            assert page.inner_text("#machine-name") == "m2 / boom1"
        finally:
            browser.close()
