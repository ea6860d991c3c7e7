"""Zenoh security as shipped in config/secure/ (issue 17), on loopback with certificates
generated here: user/password with a dictionary file, TLS, mutual TLS, and the access-control
policy (default deny; UI users read state, operators also command, the gateway's own session
everything under its root).  The gateway side is the gateway's own Zenoh layer (ZenohBus with
its config built by zenoh_config from the shipped YAML), answering a real command table."""

from __future__ import annotations

import datetime
import ipaddress
import json
import threading
import time
from pathlib import Path

import pytest
import yaml
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from harness import free_port

from gateway.bus.commands import CommandTable, GotoPayload, NoPayload
from gateway.bus.session import ZenohBus
from gateway.config import parse_config

pytestmark = pytest.mark.timeout(120)

SECURE = Path(__file__).resolve().parent.parent / "config" / "secure"
SHIPPED_DIR = "/etc/hdlr-gateway/secure"
ROOT = "hdlr/sim/boom1"
PASSWORDS = dict(line.split(":", 1) for line in (SECURE / "users.txt").read_text().split())


# -- a PKI of our own -----------------------------------------------------------------------
def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(key, path: Path) -> None:
    path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )


def _ca(cn: str):
    key = _key()
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(True, False, False, False, False, True, True, False, False), critical=True)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _leaf(ca_key, ca_cert, cn: str):
    key = _key()
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    ca_key, ca_cert = _ca("hdlr-test-ca")
    (d / "ca.crt").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    for cn in ("gateway", "ui", "operator"):
        key, cert = _leaf(ca_key, ca_cert, cn)
        (d / f"{cn}.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(key, d / f"{cn}.key")
    _, rogue = _ca("rogue-ca")
    (d / "rogue-ca.crt").write_bytes(rogue.public_bytes(serialization.Encoding.PEM))
    (d / "users.txt").write_text((SECURE / "users.txt").read_text())
    return d


# -- the gateway side ----------------------------------------------------------------------
class SecureGateway:
    """The shipped config's Zenoh session: ZenohBus + a command table + state published."""

    def __init__(self, name: str, pki: Path) -> None:
        text = (SECURE / name).read_text().replace(SHIPPED_DIR, str(pki))
        data = yaml.safe_load(text)
        port = free_port()
        proto = data["zenoh"]["listen"][0].split("/", 1)[0]
        host = "localhost" if proto == "tls" else "127.0.0.1"
        self.endpoint = f"{proto}/{host}:{port}"
        data["zenoh"]["listen"] = [self.endpoint]
        self.cfg = parse_config(data, name)
        assert self.cfg.key_root == ROOT
        self.bus = ZenohBus(self.cfg.zenoh, self.cfg.key_root)
        self.bus.open()
        self.commands: list[str] = []
        table = CommandTable()
        table.add("status", NoPayload, lambda a: self.commands.append("status") or {"mode": "FUSED"}, "")
        table.add("positioning/goto", GotoPayload, lambda a: self.commands.append("goto") or {}, "")
        self.bus.serve(table)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self._thread.start()

    def _publish(self) -> None:
        while not self._stop.is_set():
            with self.bus.lock:
                self.bus.put("health", {"mode": "FUSED"})
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.bus.close()


@pytest.fixture
def gateway(request, pki):
    gws: list[SecureGateway] = []

    def start(name: str) -> SecureGateway:
        gw = SecureGateway(name, pki)
        gws.append(gw)
        return gw

    yield start
    for gw in gws:
        gw.close()


def client(endpoint: str, **settings) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "3000")
    for path, value in settings.items():
        conf.insert_json5(path, json.dumps(value))
    return zenoh.open(conf)


def user(name: str, password: str | None = None) -> dict:
    return {
        "transport/auth/usrpwd/user": name,
        "transport/auth/usrpwd/password": PASSWORDS[name] if password is None else password,
    }


def tls(pki: Path, cert: str | None = None, ca: str = "ca.crt") -> dict:
    s = {"transport/link/tls/root_ca_certificate": str(pki / ca)}
    if cert is not None:
        s |= {
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/connect_certificate": str(pki / f"{cert}.crt"),
            "transport/link/tls/connect_private_key": str(pki / f"{cert}.key"),
        }
    return s


def receives_state(session: zenoh.Session, timeout: float = 5.0) -> bool:
    got: list[str] = []
    sub = session.declare_subscriber(f"{ROOT}/**", lambda s: got.append(str(s.key_expr)))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not got:
        time.sleep(0.05)
    sub.undeclare()
    return f"{ROOT}/health" in got


def command_replies(session: zenoh.Session, key: str = "cmd/status", payload: dict | None = None) -> list[dict]:
    kwargs = {"timeout": 2.0} | ({"payload": json.dumps(payload)} if payload is not None else {})
    out = []
    for reply in session.get(f"{ROOT}/{key}", **kwargs):
        if reply.ok is not None:
            out.append(json.loads(reply.ok.payload.to_string()))
        else:
            out.append({"error": reply.err.payload.to_string()})
    return out


def refused(endpoint: str, **settings) -> bool:
    try:
        s = client(endpoint, **settings)
    except zenoh.ZError:
        return True
    s.close()
    return False


# -- the tests -------------------------------------------------------------------------------
def test_the_shipped_policy_is_the_one_in_acl_json5():
    text = (SECURE / "acl.json5").read_text()
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))
    acl = json.loads(zenoh.Config.from_json5("{access_control: " + body + "}").get_json("access_control"))
    for name in ("gateway-usrpwd.yaml", "gateway-tls.yaml", "gateway-mtls.yaml"):
        settings = yaml.safe_load((SECURE / name).read_text())["zenoh"]["settings"]
        assert settings["access_control"] == acl, name
        assert acl["default_permission"] == "deny" and acl["enabled"] is True


def test_usrpwd_ui_reads_state_but_gets_no_command_reply_and_the_operator_commands(gateway):
    gw = gateway("gateway-usrpwd.yaml")
    ui = client(gw.endpoint, **user("ui"))
    try:
        assert receives_state(ui)
        assert command_replies(ui) == []
        assert command_replies(ui, "positioning/goto", {"joints": [0.0] * 6}) == []
        assert gw.commands == [], "a UI user's command never reached a handler"
    finally:
        ui.close()
    op = client(gw.endpoint, **user("operator"))
    try:
        assert receives_state(op)
        assert command_replies(op) == [{"ok": True, "mode": "FUSED"}]
        assert gw.commands == ["status"]
    finally:
        op.close()


def test_usrpwd_wrong_password_and_no_credentials_are_refused(gateway):
    gw = gateway("gateway-usrpwd.yaml")
    assert refused(gw.endpoint, **user("operator", "not-the-password"))
    assert refused(gw.endpoint, **user("intruder", "whatever"))
    assert refused(gw.endpoint)


def test_tls_with_the_ca_works_and_without_it_is_refused(gateway, pki):
    gw = gateway("gateway-tls.yaml")
    op = client(gw.endpoint, **user("operator"), **tls(pki))
    try:
        assert receives_state(op)
        assert command_replies(op) == [{"ok": True, "mode": "FUSED"}]
    finally:
        op.close()
    assert refused(gw.endpoint, **user("operator"))  # no CA: the server's certificate is not trusted
    assert refused(gw.endpoint, **user("operator"), **tls(pki, ca="rogue-ca.crt"))
    assert refused(gw.endpoint.replace("tls/", "tcp/"), **user("operator"))  # plain TCP to a TLS port


def test_mtls_subjects_are_the_certificates_common_names(gateway, pki):
    gw = gateway("gateway-mtls.yaml")
    ui = client(gw.endpoint, **tls(pki, cert="ui"))
    try:
        assert receives_state(ui)
        assert command_replies(ui) == []
    finally:
        ui.close()
    op = client(gw.endpoint, **tls(pki, cert="operator"))
    try:
        assert command_replies(op) == [{"ok": True, "mode": "FUSED"}]
    finally:
        op.close()
    assert refused(gw.endpoint, **tls(pki))  # no client certificate
    assert gw.commands == ["status"]
