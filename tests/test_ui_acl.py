"""The cabin UI under Zenoh access control: a read-only user's page has no controls and its
forged commands are refused by Zenoh; an operator's goto works."""

from __future__ import annotations

import json
import time

import pytest
import zenoh
from harness import GatewayProcess, free_port, make_config
from ui_harness import ARTIFACTS, UiProcess, chromium_path, zenoh_user_file

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]

STARTUP_S = 120.0
UP = {"MARKER_ONLY", "FUSED", "SLAM_ONLY"}
USERS = {"gateway": "gateway-pw", "operator": "operator-pw", "viewer": "viewer-pw"}


def access_control() -> dict:
    """The policy of config/site/router.json5, here enforced by the gateway itself (the UIs
    connect to it directly, without a router)."""
    state = ["put", "delete", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber"]
    commands = ["hdlr/*/*/cmd/**", "hdlr/*/*/sim/fault"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "read-state",
                "messages": [*state, "liveliness_query"],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": ["hdlr/**"],
            },
            {
                "id": "command",
                "messages": ["declare_queryable", "query", "reply"],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": commands,
            },
        ],
        "subjects": [
            {"id": "gateways", "usernames": ["gateway"]},
            {"id": "operators", "usernames": ["operator"]},
            {"id": "viewers", "usernames": ["viewer"]},
        ],
        "policies": [
            {"rules": ["read-state", "command"], "subjects": ["gateways", "operators"]},
            {"rules": ["read-state"], "subjects": ["viewers"]},
        ],
    }


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acl")
    users = tmp / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))

    def secure(d):
        d["zenoh"]["rates_hz"].update({"health": 5, "joints": 20})
        d["processes"]["startup_grace_ms"] = 60000  # imports on a loaded 2-core machine
        d["zenoh"]["settings"] = {
            "transport/auth/usrpwd": {"user": "gateway", "password": USERS["gateway"], "dictionary_file": str(users)},
            "access_control": access_control(),
        }

    path, data = make_config(tmp, secure)
    endpoint = data["zenoh"]["listen"][0]
    root = f"hdlr/{data['machine']}/{data['boom']}"
    gw = GatewayProcess(path)
    uis = []
    try:
        viewer = UiProcess(
            free_port(), endpoint, tmp / "viewer.log", zenoh_user_file(tmp / "viewer.json5", "viewer", USERS["viewer"])
        )
        uis.append(viewer)
        operator = UiProcess(
            free_port(),
            endpoint,
            tmp / "operator.log",
            zenoh_user_file(tmp / "operator.json5", "operator", USERS["operator"]),
        )
        uis.append(operator)
        yield {"gw": gw, "viewer": viewer, "operator": operator, "endpoint": endpoint, "root": root, "tmp": tmp}
    finally:
        for ui in uis:
            ui.close()
        gw.close()


def _gateway(ui: UiProcess, root: str, predicate, timeout: float, what: str) -> dict:
    gateways = ui.wait_site(lambda gs: any(g["root"] == root and predicate(g) for g in gs), timeout, what)
    return next(g for g in gateways if g["root"] == root)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            yield b
        finally:
            b.close()


def test_a_viewer_sees_no_controls_and_its_forged_commands_are_refused(secured, browser):
    viewer, root = secured["viewer"], secured["root"]
    _gateway(viewer, root, lambda g: g["alive"] and g["mode"] in UP, STARTUP_S, "the gateway up, seen by the viewer")
    _gateway(viewer, root, lambda g: g["can_command"] is False, 30, "the viewer's command access probed")
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(viewer.url)
    page.wait_for_function("() => Number(document.body.dataset.updates || 0) > 5", timeout=30_000)
    # a mode is shown (a loaded machine may drop into HALT for a moment: still a mode)
    assert page.inner_text("#mode") in UP | {"HALT"}
    assert not page.is_visible("#controls")
    # a forged command from the page: the UI server forwards it as the viewer, Zenoh drops it
    for name, payload in (("mode", {"controller": "hold"}), ("positioning/abort", None)):
        reply = page.evaluate("([n, p]) => hdlr.command(n, p)", [name, payload])
        assert reply["ok"] is False and reply["answer"].get("no_reply") is True, reply
    # and straight from a Zenoh session that logs in as the viewer: no reply either
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([secured["endpoint"]]))
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": "viewer", "password": USERS["viewer"]}))
    with zenoh.open(conf) as session:
        replies = list(session.get(f"{root}/cmd/mode", payload=json.dumps({"controller": "hold"}), timeout=3))
        assert replies == []
        # the viewer does read the state keys
        got = []
        sub = session.declare_subscriber(f"{root}/health", lambda s: got.append(s))
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        assert got
    # nothing changed: the controller is still idle
    time.sleep(0.5)
    g = _gateway(secured["operator"], root, lambda g: g["alive"], 10, "the gateway")
    assert g["controller"] == "idle", g
    page.close()


def test_an_operator_sees_the_controls_and_its_goto_works(secured, browser):
    operator, root = secured["operator"], secured["root"]
    _gateway(operator, root, lambda g: g["alive"] and g["mode"] in UP, STARTUP_S, "the gateway up")
    _gateway(operator, root, lambda g: g["can_command"] is True, 30, "the operator's command access probed")
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(operator.url)
    page.wait_for_selector("#controls", state="visible", timeout=30_000)
    page.wait_for_selector("#goto-joints input", timeout=30_000)
    # a goto to where the joints were when the form was filled: within the limits, a short way
    # (refused in HALT, and dropped by one: a starved gateway may pass through HALT for a
    # moment, so a goto that did not take is sent again, three times at most)
    for _ in range(3):
        page.wait_for_function("(up) => up.includes(document.getElementById('mode').textContent)", arg=sorted(UP))
        page.evaluate("() => { document.getElementById('reply').textContent = ''; }")
        page.click("#btn-goto")
        page.wait_for_function("() => document.getElementById('reply').textContent.startsWith('positioning/goto')")
        reply = page.inner_text("#reply")
        if "in HALT" in reply:
            continue
        assert reply.startswith("positioning/goto: ok"), reply
        try:
            _gateway(operator, root, lambda g: g["controller"] == "joint_goto", 10, "the joint_goto controller")
            break
        except AssertionError:
            continue
    else:
        raise AssertionError(f"the goto never ran; last reply {reply!r}")
    page.wait_for_function(
        "() => document.getElementById('progress-text').textContent.startsWith('joint_goto')", timeout=10_000
    )
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "ui-operator.png"), full_page=True)
    page.click("#btn-abort")
    _gateway(operator, root, lambda g: g["controller"] == "idle", 10, "idle after abort")
    page.close()
