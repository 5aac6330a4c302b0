"""The three-host rig's Zenoh routers (services/zenoh-configs/hosts/), with real sessions over 127.0.0.1.

The shipped files put the IMU, the cold-atom sensor and the navigator on three hosts, each with a
``qhil router``; the IMU's and the cold-atom host's routers link to the navigator host's over mutual TLS,
each with its own user and password, and the navigator host's router says in its access control what each
host may publish.  Here the three routers run in one process on loopback (the rig's link addresses
replaced by 127.0.0.1 ports; ``tests/test_vm_hosts.py`` runs them on three network namespaces in the QEMU
guest).  Expected, from the files' own rules:
- what a host may publish reaches the navigator's host, through two routers (its own and the navigator's);
- the run's start epoch, put on the navigator's host, reaches both remote hosts, and their services'
  liveliness tokens reach the navigator's host (what a run needs to start);
- what a host may not publish never arrives: the IMU host forging a cold-atom sample, the cold-atom host an
  altimeter fix or a navigation solution;
- a router with the wrong password, or a certificate from another CA, never links.
"""
from __future__ import annotations

import queue
import re
import shutil
import time
from pathlib import Path

import pytest

from services.bus.connections import open_zenoh
from test_security_zenoh import free_port, subscribe, until_routed, wait_for
from tls_certs import make_host_pki

HOSTS = Path(__file__).resolve().parents[1] / "services" / "zenoh-configs" / "hosts"
LINKS = ("10.77.1.2:7450", "10.77.2.2:7450")
"""The rig's link addresses in the shipped files (the navigator's host towards the IMU's and the cold-atom host)."""


class Rig:
    """The shipped files in ``folder`` (the working directory), every endpoint moved to a free loopback port."""

    def __init__(self, folder: Path):
        self.folder = folder
        make_host_pki(folder / "certs", ())
        for host in ("nav", "imu", "ca"):
            shutil.copy(HOSTS / f"users-{host}.txt", folder)
        self.link = {a: f"127.0.0.1:{free_port()}" for a in LINKS}
        self.local = {name: free_port() for name in ("nav", "imu", "ca")}
        for name in ("router-nav", "router-imu", "router-ca", "nav-local", "imu-local", "ca-local"):
            self.write(name, name)

    def write(self, src: str, dst: str, *edits: tuple[str, str]) -> str:
        text = (HOSTS / f"{src}.json5").read_text()
        for a, b in self.link.items():
            text = text.replace(a, b)
        host = src.split("-")[1] if src.startswith("router-") else src.split("-")[0]
        text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{self.local[host]}")
        for old, new in edits:
            assert old in text, old
            text = text.replace(old, new)
        assert not re.search(r"\"(tcp|tls)/10\.77\.", text)  # no endpoint is left to leave loopback
        (self.folder / f"{dst}.json5").write_text(text)
        return f"{dst}.json5"

    def client(self, host: str):
        """A service on ``host`` ("nav", "imu", "ca"): a client of its own router with the host's file, as
        ``qhil imu --zenoh-config imu-local.json5``."""
        return open_zenoh(None, False, f"{host}-local.json5")


@pytest.fixture
def rig(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return Rig(tmp_path)


def routers(rig: Rig, imu: str = "router-imu.json5", ca: str = "router-ca.json5"):
    from contextlib import ExitStack
    stack = ExitStack()
    for f in ("router-nav.json5", imu, ca):
        stack.enter_context(open_zenoh(None, False, f, mode="router"))
    return stack


def absent(q: queue.Queue, got: list, forged: tuple) -> None:
    """After the genuine sample behind it has come: a second more for a forged one routed late, then none."""
    time.sleep(1.0)
    while not q.empty():
        got.append(q.get())
    assert forged not in got, got


def test_each_host_publishes_what_it_may_and_the_run_starts_across_them(rig):
    with routers(rig), rig.client("nav") as nav, rig.client("imu") as imu, \
            rig.client("ca") as ca:
        sub, q = subscribe(nav)
        try:
            until_routed(ca, "qhil/qhil1/cold_atom/gyro", q)  # through the ca router and the nav router
            until_routed(imu, "qhil/qhil1/clock/done/imu-emulator", q)
            # the IMU host forges a cold-atom sample, the cold-atom host an altimeter fix and a solution
            imu.put("qhil/qhil1/cold_atom/gyro", b"forged-by-imu-host")
            ca.put("qhil/qhil1/altimeter", b"forged-by-ca-host")
            ca.put("qhil/qhil1/nav/solution", b"forged-solution")
            imu.put("qhil/qhil1/clock/done/imu-emulator", b"imu-done")  # behind each forgery, a sample allowed
            ca.put("qhil/qhil1/cold_atom/accel", b"genuine")
            got = wait_for(q, b"genuine", 30.0)
            if ("qhil/qhil1/clock/done/imu-emulator", b"imu-done") not in got:
                got += wait_for(q, b"imu-done", 30.0)
            for forged in (("qhil/qhil1/cold_atom/gyro", b"forged-by-imu-host"),
                           ("qhil/qhil1/altimeter", b"forged-by-ca-host"),
                           ("qhil/qhil1/nav/solution", b"forged-solution")):
                absent(q, got, forged)
        finally:
            sub.undeclare()
        # the start epoch, from the navigator's host, reaches both remote hosts
        for remote in (imu, ca):
            sub, q = subscribe(remote, "qhil/qhil1/clock/start")
            try:
                until_routed(nav, "qhil/qhil1/clock/start", q)
            finally:
                sub.undeclare()
        # a remote service's liveliness token is seen on the navigator's host
        seen: queue.Queue = queue.Queue()
        watch = nav.liveliness().declare_subscriber("qhil/qhil1/health/*", lambda s: seen.put(str(s.key_expr)),
                                                    history=True)
        token = ca.liveliness().declare_token("qhil/qhil1/health/cold-atom-emulator")
        try:
            assert seen.get(timeout=30.0) == "qhil/qhil1/health/cold-atom-emulator"
        finally:
            token.undeclare()
            watch.undeclare()


@pytest.mark.parametrize("edit", [("change-me-ca", "wrong-password"), ("certs/ca-host.pem", "certs/rogue.pem")],
                         ids=["wrong password", "another CA"])
def test_a_router_without_the_credentials_never_links(rig, edit):
    bad = rig.write("router-ca", "router-ca-bad", edit,
                    *([("certs/ca-host.key", "certs/rogue.key")] if "rogue" in edit[1] else []))
    with routers(rig, ca=bad), rig.client("nav") as nav, rig.client("imu") as imu, \
            rig.client("ca") as ca:
        sub, q = subscribe(nav)
        try:
            until_routed(imu, "qhil/qhil1/clock/done/imu-emulator", q)  # the good link is up
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                ca.put("qhil/qhil1/cold_atom/gyro", b"unlinked")
                time.sleep(0.2)
            got = []
            absent(q, got, ("qhil/qhil1/cold_atom/gyro", b"unlinked"))
        finally:
            sub.undeclare()
