"""Test harness: run qhil's services in a QEMU guest with a stock Debian kernel and a real ``vcan0``.

The development and CI machines' kernel has no CAN; the Debian kernel in
``/boot`` does (``can``, ``can-raw``, ``vcan`` as modules).  virtme-ng (``vng``)
boots it in QEMU (software emulation, ``--disable-kvm``) on a read-only view
of the host's root filesystem, so the project's virtual environment runs inside
unchanged.  Test code only; nothing in ``hil/``, ``services/`` or
``protocols/`` depends on it.

Why the staging: under QEMU's software emulation every page fault on the
host filesystem (9p, mounted ``cache=none``) costs tens of ms, so a cold
``import services.navigator`` (numpy, scipy, numba + 178 MB llvmlite) took
90 s in the guest.  :func:`prepare_host_caches` therefore builds on the host,
into the run's writable directory, the byte code (``PYTHONPYCACHEPREFIX``),
numba's compiled kernels for a *generic* x86-64 CPU (so the cache is valid
for the guest's emulated CPU: ``NUMBA_CPU_NAME=generic``) and matplotlib's
font cache; the guest script (:data:`STAGE_SH`) copies the interpreter, the
site-packages files the services open (listed by an audit hook during a
host run) and those caches into guest RAM (tmpfs) and lays them over the
original paths with a read-only overlay.

Requirements on the host: ``qemu-system-x86_64``, a ``/boot/vmlinuz-*``
(package ``linux-image-amd64``), ``busybox`` (virtme-ng builds an initramfs
with it) and ``vng`` (``pip install virtme-ng``) beside the interpreter.
:func:`missing` names whichever is absent.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The repository root (the guest sees the same path)."""

BIN = Path(sys.executable).parent
PYTHON = str(Path(sys.executable))
SITE = sysconfig.get_paths()["purelib"]
BASE = sys.base_prefix



def newest_kernel() -> Path | None:
    """The newest ``/boot/vmlinuz-*`` by version number, or None."""
    def key(p: Path):
        return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", p.name)]
    found = sorted(Path("/boot").glob("vmlinuz-*"), key=key)
    return found[-1] if found else None


def vng() -> str | None:
    """The ``vng`` executable, beside this interpreter or on PATH."""
    here = BIN / "vng"
    return str(here) if here.exists() else shutil.which("vng")


def missing() -> str | None:
    """Why a guest cannot be booted here (a skip reason), or None if everything is present."""
    if shutil.which("qemu-system-x86_64") is None:
        return "qemu-system-x86_64 not installed (apt-get install qemu-system-x86)"
    if newest_kernel() is None:
        return "no /boot/vmlinuz-* (apt-get install linux-image-amd64)"
    if shutil.which("busybox") is None:
        return "busybox not installed (apt-get install busybox-static); virtme-ng needs it for the initramfs"
    if vng() is None:
        return "vng not installed (pip install virtme-ng)"
    if not os.access(newest_kernel(), os.R_OK):
        return f"{newest_kernel()} is not readable"
    return None


def guest_env(stage: Path) -> dict[str, str]:
    """Environment for Python inside the guest (and for the host warm-up that fills the caches)."""
    return {"PYTHONPYCACHEPREFIX": str(stage / "pyc"), "NUMBA_CACHE_DIR": str(stage / "numba"),
            "NUMBA_CPU_NAME": "generic", "MPLCONFIGDIR": str(stage / "mpl"), "MAVLINK20": "1",
            "PYTHONUNBUFFERED": "1"}


def prepare_host_caches(stage: Path, timeout_s: float = 300.0) -> None:
    """Build ``stage/files.tar`` (interpreter and site-packages files the services open) and
    ``stage/caches.tar`` (byte code, numba kernels for a generic CPU, matplotlib font cache).

    Runs this module as a script in ``--collect`` mode: a short embedded ``qhil run``
    plus the imports of the process-mode services and the MAVLink receiver, with an
    audit hook recording every file opened and ``/proc/self/maps`` for shared libraries.
    """
    import tarfile
    stage.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(guest_env(stage))
    listing = stage / "files.txt"
    subprocess.run([PYTHON, str(Path(__file__).resolve()), "--collect", str(listing), str(stage / "warm")],
                   cwd=ROOT, env=env, check=True, timeout=timeout_s, capture_output=True)
    files = sorted(set(listing.read_text().split("\n")) - {""})
    with tarfile.open(stage / "files.tar", "w") as tar:
        for f in files:
            tar.add(f, arcname=f.lstrip("/"), recursive=False)
    with tarfile.open(stage / "caches.tar", "w") as tar:
        for sub in ("pyc", "numba", "mpl"):
            if (stage / sub).exists():
                tar.add(stage / sub, arcname=sub)


def _collect(listing: str, warm: str) -> None:
    """``--collect``: run the services briefly and list the files under the interpreter and site-packages."""
    opened: set[str] = set()

    def hook(event, args):
        if event == "open" and isinstance(args[0], str):
            opened.add(args[0])
    sys.addaudithook(hook)
    import importlib
    for m in ("services.navigator", "services.emulators", "services.pipeline", "services.commands",
              "services.connections", "pymavlink.mavutil", "pymavlink.dialects.v20.common",
              "pymavlink.dialects.v20.ardupilotmega", "can.interfaces.socketcan", "can.interfaces.virtual",
              "matplotlib.pyplot", "zenoh", "json", "runpy", "tomllib"):
        importlib.import_module(m)
    from services import cli
    try:
        cli.main(["run", "--duration", "5", "--mavlink", "", "--out", warm])
    except SystemExit:
        pass
    with open("/proc/self/maps") as f:
        for line in f:
            parts = line.split()
            if len(parts) >= 6 and parts[5].startswith("/"):
                opened.add(parts[5])
    for m in list(sys.modules.values()):
        f = getattr(m, "__file__", None)
        if isinstance(f, str):
            opened.add(f)
    roots = (os.path.realpath(BASE) + "/", os.path.realpath(SITE) + "/")
    keep = set()
    for p in opened:
        p = os.path.realpath(os.path.abspath(p))
        if p.startswith(roots) and os.path.isfile(p):
            keep.add(p)
    Path(listing).write_text("\n".join(sorted(keep)) + "\n")


STAGE_SH = f"""
# Unpack the files the services open (listed on the host) into guest RAM and lay them over the originals
# with a read-only overlay: anything not in the archive still comes from the host filesystem.
stage_python() {{
    mkdir -p /tmp/qhil-stage/root /tmp/qhil-stage/cache
    tar -C /tmp/qhil-stage/root -xf "$1/files.tar" || return 1
    for d in {os.path.realpath(BASE)} {os.path.realpath(SITE)}; do
        [ -d /tmp/qhil-stage/root$d ] && mount -t overlay overlay -o lowerdir=/tmp/qhil-stage/root$d:$d $d
    done
    tar -C /tmp/qhil-stage/cache -xf "$1/caches.tar" || return 1
    export PYTHONPYCACHEPREFIX=/tmp/qhil-stage/cache/pyc NUMBA_CACHE_DIR=/tmp/qhil-stage/cache/numba \\
           MPLCONFIGDIR=/tmp/qhil-stage/cache/mpl
}}
"""
"""Shell function ``stage_python STAGE_DIR`` for guest scripts (see the module docstring)."""

VCAN_SH = """
setup_vcan() {
    modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 \\
        && ip link set up vcan0 && ip link set lo up
}
"""
"""Shell function ``setup_vcan``: a CAN FD capable vcan0 (MTU 72) and loopback up."""


def guest_script(out: Path, body: str, stage: Path) -> str:
    """A complete guest script: env, vcan0, staging, then ``body``; its own log in ``out/guest.log``."""
    env = " ".join(f"{k}={shlex.quote(v)}" for k, v in guest_env(stage).items())
    return f"""#!/bin/sh
exec > {out}/guest.log 2>&1
export {env}
export PATH={BIN}:$PATH HOME=/tmp
{VCAN_SH}
{STAGE_SH}
t0=$(date +%s)
setup_vcan || {{ echo "vcan0 setup failed"; echo 90 > {out}/guest.rc; exit 0; }}
ip -details link show vcan0
stage_python {stage}
echo "staged in $(( $(date +%s) - t0 )) s"
cd {ROOT}
{body}
echo $? > {out}/guest.rc
"""


def boot(script: Path, rwdir: Path, timeout_s: float, memory: str = "2G", cpus: int | None = None
         ) -> subprocess.CompletedProcess:
    """Boot the newest /boot kernel in QEMU (no KVM) and run ``script`` in it as root; returns vng's result."""
    cmd = [vng(), "--run", str(newest_kernel()), "--disable-kvm", "--user", "root", "--memory", memory,
           "--rwdir", str(rwdir), "--exec", str(script)]
    if cpus:
        cmd += ["--cpus", str(cpus)]
    env = dict(os.environ, PATH=f"{BIN}:{os.environ.get('PATH', '')}")
    t0 = time.monotonic()
    # own session, so that a timeout ends vng and the QEMU it started (their process group), nothing else
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        err += f"\nvm_harness: guest killed after {timeout_s:.0f} s"
    r = subprocess.CompletedProcess(cmd, p.returncode, out, err)
    r.wall_s = time.monotonic() - t0
    return r


def write_script(out: Path, body: str, stage: Path, name: str = "guest.sh") -> Path:
    path = out / name
    path.write_text(guest_script(out, body, stage))
    path.chmod(0o755)
    return path


def pipeline_body(out: Path, speed: float, duration_s: float, seed: int = 1, mav_port: int = 14561,
                  zenoh_port: int = 7447, extra: str = "") -> str:
    """Guest commands: a MAVLink receiver process, then ``qhil run --can socketcan:vcan0`` (services as processes).

    Writes into ``out``: ``mavlink.jsonl`` (receiver), ``run/navigator.npz`` and
    ``run/run_solutions.npz`` (the run), ``run.log``, ``run.rc``, ``receiver.rc``.
    """
    return f"""
{PYTHON} {ROOT}/tests/mavlink_receiver.py --url udpin:127.0.0.1:{mav_port} --out {out}/mavlink.jsonl \\
    --ready /tmp/receiver.ready > {out}/receiver.log 2>&1 &
RX=$!
i=0; while [ ! -e /tmp/receiver.ready ] && [ $i -lt 600 ]; do sleep 0.2; i=$((i+1)); done
echo "receiver ready after $((i/5)) s"
{extra}
{PYTHON} -m services.cli run --can socketcan:vcan0 --zenoh tcp/127.0.0.1:{zenoh_port} \\
    --mavlink udpout:127.0.0.1:{mav_port} --speed {speed} --duration {duration_s} --seed {seed} \\
    --out {out}/run > {out}/run.log 2>&1
echo $? > {out}/run.rc
sleep 1
kill -INT $RX; wait $RX; echo $? > {out}/receiver.rc
"""


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--collect":
        _collect(sys.argv[2], sys.argv[3])
    else:
        sys.exit("usage: vm_harness.py --collect LISTING WARM_OUT_DIR")
