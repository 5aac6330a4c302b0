"""Zenoh security by configuration, with real TLS sessions over 127.0.0.1.

The shipped example files (services/zenoh-configs/: a router with TLS, mutual
TLS, user/password and access control; navigator, emulator and ground
clients) are copied into a temporary folder with a throwaway CA and
certificates (tests/tls_certs.py), their port replaced by a free one, and
opened through :func:`services.bus.connections.open_zenoh`, as the services do.
A client that does not trust the router's CA, a client without a certificate
(or with one from another CA), a wrong password or an unknown user are
refused; the ground station, which may only listen, cannot put a sample that
reaches another session.
"""
from __future__ import annotations

import queue
import shutil
import socket
import time
from pathlib import Path

import pytest

from services.bus.connections import ConfigError, open_zenoh
from tls_certs import make_pki

EXAMPLES = Path(__file__).resolve().parents[1] / "services" / "zenoh-configs"
KEY = "qhil/qhil1/nav/solution"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Setup:
    """The example configs in ``folder`` (the working directory), on ``port``; :meth:`variant` edits one."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.port = free_port()
        make_pki(folder / "certs")
        shutil.copy(EXAMPLES / "users.txt", folder / "users.txt")
        for name in ("router", "navigator", "emulator", "ground"):
            self.variant(name, name)

    def variant(self, src: str, dst: str, *edits: tuple[str, str]) -> str:
        text = (EXAMPLES / f"{src}.json5").read_text()
        text = text.replace("127.0.0.1:7447", f"127.0.0.1:{self.port}").replace("timeout_ms: 5000", "timeout_ms: 1000")
        for old, new in edits:
            assert old in text, old
            text = text.replace(old, new)
        (self.folder / f"{dst}.json5").write_text(text)
        return f"{dst}.json5"


@pytest.fixture
def setup(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return Setup(tmp_path)


def refused(config: str) -> str:
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as err:
        with open_zenoh(None, False, config):
            pass
    assert time.monotonic() - t0 < 30  # refused, not left hanging (30 s: a busy machine slows the TLS handshake)
    msg = str(err.value)
    assert "\n" not in msg and "cannot open a session" in msg, msg
    return msg


def subscribe(session, key: str = "qhil/**") -> tuple[object, queue.Queue]:
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
    return sub, q


def wait_for(q: queue.Queue, payload: bytes, timeout_s: float = 5.0) -> list:
    got, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got.append(q.get(timeout=0.1))
        except queue.Empty:
            continue
        if got[-1][1] == payload:
            return got
    raise AssertionError(f"{payload!r} did not arrive within {timeout_s} s; got {got}")


PROBE = b"probe"


def until_routed(sender, key: str, q: queue.Queue, timeout_s: float = 30.0) -> None:
    """Put PROBE on ``key`` from ``sender`` every 0.2 s until it reaches the subscriber feeding ``q`` (the
    subscription has propagated through the router), then empty ``q``: a wait for the route, not a fixed sleep."""
    deadline = time.monotonic() + timeout_s
    while True:
        sender.put(key, PROBE)
        try:
            if q.get(timeout=0.2)[1] == PROBE:
                break
        except queue.Empty:
            pass
        assert time.monotonic() < deadline, f"TIMEOUT: no route from the sender to the subscriber of {key} in {timeout_s} s"
    time.sleep(0.2)  # the probes still in flight
    while not q.empty():
        q.get()


def test_tls_mtls_usrpwd_acl_allowed_traffic_flows(setup):
    with open_zenoh(None, True, "router.json5"), open_zenoh(None, False, "navigator.json5") as nav, \
            open_zenoh(None, False, "ground.json5") as ground:
        sub, q = subscribe(ground)
        try:
            until_routed(nav, KEY, q)
            nav.put(KEY, b"genuine")
            assert wait_for(q, b"genuine") == [(KEY, b"genuine")]
        finally:
            sub.undeclare()


def test_acl_denies_a_put_the_rules_do_not_allow(setup):
    with open_zenoh(None, True, "router.json5"), open_zenoh(None, False, "navigator.json5") as nav, \
            open_zenoh(None, False, "ground.json5") as ground, open_zenoh(None, False, "emulator.json5") as emu:
        sub, q = subscribe(nav)
        try:
            until_routed(emu, "qhil/qhil1/altimeter", q)  # the subscription is known to the router
            ground.put(KEY, b"forged")  # the ground station may listen only
            emu.put("qhil/qhil1/altimeter", b"genuine")
            got = wait_for(q, b"genuine", timeout_s=30.0)
            time.sleep(1.0)  # an absence cannot be waited for: a forged put routed late would arrive in this second
            while not q.empty():
                got.append(q.get())
            assert (KEY, b"forged") not in got and ("qhil/qhil1/altimeter", b"genuine") in got
        finally:
            sub.undeclare()


def test_client_that_does_not_trust_the_router_ca_is_refused(setup):
    setup.variant("navigator", "rogue-ca", ('root_ca_certificate: "certs/ca.pem"', 'root_ca_certificate: "certs/rogue-ca.pem"'))
    with open_zenoh(None, True, "router.json5"):
        refused("rogue-ca.json5")
        with open_zenoh(None, False, "navigator.json5"):  # the same router takes a good client
            pass


def test_mtls_client_without_certificate_or_with_a_foreign_one_is_refused(setup):
    no_cert = setup.variant("navigator", "no-cert", ("enable_mtls: true,", "enable_mtls: false,"),
                            ('connect_certificate: "certs/client.pem",', ""),
                            ('connect_private_key: "certs/client.key",', ""))
    foreign = setup.variant("navigator", "foreign", ("certs/client.pem", "certs/rogue.pem"),
                            ("certs/client.key", "certs/rogue.key"))
    with open_zenoh(None, True, "router.json5"):
        refused(no_cert)
        refused(foreign)
    # the same client without a certificate is let in once the router does not ask for one
    setup.variant("router", "router", ("enable_mtls: true,", "enable_mtls: false,"))
    with open_zenoh(None, True, "router.json5"), open_zenoh(None, False, no_cert):
        pass


def test_wrong_password_or_unknown_user_is_refused(setup):
    wrong = setup.variant("navigator", "wrong-pw", ('password: "change-me-navigator"', 'password: "guess"'))
    unknown = setup.variant("navigator", "unknown", ('user: "navigator"', 'user: "mallory"'))
    with open_zenoh(None, True, "router.json5"):
        refused(wrong)
        refused(unknown)
        with open_zenoh(None, False, "navigator.json5"):
            pass


def test_peer_tls_listener_as_the_navigator_runs_it(setup):
    """The services' own topology: the navigator peer listens (--listen) on tls/, an emulator peer connects."""
    listener = setup.variant("router", "nav-peer", ('mode: "router"', 'mode: "peer"'),
                             ("access_control: {\n    enabled: true", "access_control: {\n    enabled: false"),
                             ('usrpwd: { dictionary_file: "users.txt" }', 'usrpwd: { dictionary_file: "users.txt",'
                              ' user: "navigator", password: "change-me-navigator" }'))
    dialer = setup.variant("emulator", "emu-peer", ('mode: "client"', 'mode: "peer"'))
    endpoint = f"tls/127.0.0.1:{setup.port}"
    with open_zenoh(endpoint, True, listener) as nav, open_zenoh(endpoint, False, dialer) as emu:
        sub, q = subscribe(nav)
        try:
            until_routed(emu, "qhil/qhil1/altimeter", q)
            emu.put("qhil/qhil1/altimeter", b"genuine")
            wait_for(q, b"genuine")
        finally:
            sub.undeclare()
    plain = setup.variant("navigator", "plain", ("tls/", "tcp/"))
    with open_zenoh(endpoint, True, listener):
        with pytest.raises(ConfigError):  # a plain-TCP client cannot talk to the TLS listener
            with open_zenoh(f"tcp/127.0.0.1:{setup.port}", False, plain):
                pass
