"""Test harness: run qhil's services in a QEMU guest with a stock Debian kernel and a real ``vcan0``.

The development and CI machines' kernel has no CAN; the Debian kernel in
``/boot`` does (``can``, ``can-raw``, ``vcan`` as modules).  virtme-ng (``vng``)
boots it in QEMU (software emulation, ``--disable-kvm``) on a read-only view
of the host's root filesystem, so the project's virtual environment runs inside
unchanged.  Test code only; nothing in ``hil/``, ``services/`` or
``protocols/`` depends on it.

Why the staging: under QEMU's software emulation every page fault on the
host filesystem (9p, mounted ``cache=none``) costs tens of ms, so a cold
``import services.navigator.service`` (numpy, scipy, numba + 178 MB llvmlite) took
90 s in the guest.  :func:`prepare_host_caches` therefore builds on the host,
into the run's writable directory, the byte code (``PYTHONPYCACHEPREFIX``),
numba's compiled kernels for a *generic* x86-64 CPU (so the cache is valid
for the guest's emulated CPU: ``NUMBA_CPU_NAME=generic``) and matplotlib's
font cache, and puts them, with the interpreter and site-packages files the
services open (listed by an audit hook during a host run), into an ext4 image
(``stage/files.ext4``, made by ``mke2fs -d``).  The guest gets the image as a
virtio disk (``/dev/vda``); the guest script (:data:`STAGE_SH`) mounts it and
lays its files over the original paths with a read-only overlay.  A disk
needs no copy in the guest: copying the same files from 9p into guest RAM
took 69-168 s of the guest's time, mounting the image takes under a second.

Requirements on the host: ``qemu-system-x86_64``, a ``/boot/vmlinuz-*``
(package ``linux-image-amd64``), ``busybox`` (virtme-ng builds an initramfs
with it), ``mke2fs`` (package ``e2fsprogs``) and ``vng`` (``pip install
virtme-ng``) beside the interpreter.  :func:`missing` names whichever is absent.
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
    if shutil.which("mke2fs") is None:
        return "mke2fs not installed (apt-get install e2fsprogs); it makes the guest's staging disk"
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


STAGE_IMAGE = "files.ext4"
"""The staging disk's file name in the stage directory."""
STAGE_IMAGE_SLACK_BYTES = 512 << 20
"""Free space (bytes) the staging disk keeps beyond its files, for the byte code and numba index files
the guest writes (the image file is sparse: free space costs no host disk)."""
CACHES = ("pyc", "numba", "mpl")
"""The cache directories of :func:`guest_env` under the stage directory."""


def prepare_host_caches(stage: Path, timeout_s: float = 300.0) -> Path:
    """Build the guest's staging disk ``stage/files.ext4`` and return its path.

    Runs this module as a script in ``--collect`` mode: a short embedded ``qhil run``
    plus the imports of the process-mode services and the MAVLink receiver, with an
    audit hook recording every file opened and ``/proc/self/maps`` for shared libraries,
    and with :func:`guest_env`'s caches (byte code, numba kernels for a generic CPU,
    matplotlib's font cache) written under ``stage``.  The image holds ``root/PATH`` for
    each listed file and ``cache/{pyc,numba,mpl}``.
    """
    stage.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(guest_env(stage))
    listing = stage / "files.txt"
    subprocess.run([PYTHON, str(Path(__file__).resolve()), "--collect", str(listing), str(stage / "warm")],
                   cwd=ROOT, env=env, check=True, timeout=timeout_s, capture_output=True)
    tree = stage / "tree"
    shutil.rmtree(tree, ignore_errors=True)
    for f in sorted(set(listing.read_text().split("\n")) - {""}):
        dest = tree / "root" / f.lstrip("/")
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(f, dest)  # the image builder reads the files once; a hard link saves a copy
        except OSError:
            shutil.copy2(f, dest)
    (tree / "cache").mkdir()
    for sub in CACHES:
        if (stage / sub).exists():
            shutil.copytree(stage / sub, tree / "cache" / sub, symlinks=True)
    return create_stage_image(tree, stage / STAGE_IMAGE)


def create_stage_image(tree: Path, image: Path) -> Path:
    """An ext4 image of directory ``tree`` (``mke2fs -d``, no journal), sparse, with
    :data:`STAGE_IMAGE_SLACK_BYTES` free; returns ``image``."""
    used = sum(p.stat().st_size + 4096 for p in tree.rglob("*") if p.is_file() and not p.is_symlink())
    image.unlink(missing_ok=True)
    with open(image, "wb") as f:
        f.truncate(((used * 5 // 4 + STAGE_IMAGE_SLACK_BYTES) >> 20) << 20)
    r = subprocess.run(["mke2fs", "-F", "-q", "-t", "ext4", "-O", "^has_journal", "-E", "lazy_itable_init=1",
                        "-d", str(tree), str(image)], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"mke2fs -d {tree} {image} failed: {r.stderr.strip()}")
    return image


def _collect(listing: str, warm: str) -> None:
    """``--collect``: run the services briefly and list the files under the interpreter and site-packages."""
    opened: set[str] = set()

    def hook(event, args):
        if event == "open" and isinstance(args[0], str):
            opened.add(args[0])
    sys.addaudithook(hook)
    import importlib
    for m in ("services.navigator.service", "services.emulators.sensors", "services.cli.pipeline", "services.cli.commands",
              "services.bus.connections", "pymavlink.mavutil", "pymavlink.dialects.v20.common",
              "pymavlink.dialects.v20.ardupilotmega", "can.interfaces.socketcan", "can.interfaces.virtual",
              "matplotlib.pyplot", "zenoh", "json", "runpy", "tomllib", "services.recording.recorder", "mcap.writer"):
        importlib.import_module(m)
    from services.cli import app as cli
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


STAGE_DEVICE = "/dev/vda"
"""The staging disk in the guest: the first (only) disk :func:`boot` attaches."""

STAGE_SH = f"""
# Mount the staging disk (the files the services open, listed on the host, and the caches) and lay its
# files over the originals with a read-only overlay: anything not on it still comes from the host filesystem.
stage_python() {{
    mkdir -p /tmp/qhil-stage
    mount -t ext4 -o noatime {STAGE_DEVICE} /tmp/qhil-stage || return 1
    for d in {os.path.realpath(BASE)} {os.path.realpath(SITE)}; do
        if [ -d /tmp/qhil-stage/root$d ]; then
            mount -t overlay overlay -o lowerdir=/tmp/qhil-stage/root$d:$d $d || return 1
        fi
    done
    export PYTHONPYCACHEPREFIX=/tmp/qhil-stage/cache/pyc NUMBA_CACHE_DIR=/tmp/qhil-stage/cache/numba \\
           MPLCONFIGDIR=/tmp/qhil-stage/cache/mpl
}}
"""
"""Shell function ``stage_python`` for guest scripts (see the module docstring)."""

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
stage_python || {{ echo "staging failed: cannot mount {STAGE_DEVICE} or lay its overlays"; echo 92 > {out}/guest.rc; exit 0; }}
echo "staged in $(( $(date +%s) - t0 )) s"
cd {ROOT}
{body}
echo $? > {out}/guest.rc
"""


def boot(script: Path, rwdir: Path, timeout_s: float, memory: str = "2G", cpus: int | None = None,
         disk: Path | None = None) -> subprocess.CompletedProcess:
    """Boot the newest /boot kernel in QEMU (no KVM) and run ``script`` in it as root; returns vng's result.

    ``disk``: an image file attached as the guest's first disk (:data:`STAGE_DEVICE`)."""
    cmd = [vng(), "--run", str(newest_kernel()), "--disable-kvm", "--user", "root", "--memory", memory,
           "--rwdir", str(rwdir), "--exec", str(script)]
    if cpus:
        cmd += ["--cpus", str(cpus)]
    if disk is not None:
        cmd += ["--disk", str(disk)]
    env = dict(os.environ, PATH=f"{BIN}:{os.environ.get('PATH', '')}")
    t0 = time.monotonic()
    # own session, so that a timeout ends vng and the QEMU it started (their process group), nothing else
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        try:
            out, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # a pipe still held open by a process outside the group
            out, err = "", ""
        err += f"\nvm_harness: guest killed after {timeout_s:.0f} s"
    r = subprocess.CompletedProcess(cmd, p.returncode, out, err)
    r.wall_s = time.monotonic() - t0
    return r


def write_script(out: Path, body: str, stage: Path, name: str = "guest.sh") -> Path:
    path = out / name
    path.write_text(guest_script(out, body, stage))
    path.chmod(0o755)
    return path



FAULTS = {"duration_s": 150.0, "speed": 0.5, "seed": 4, "bus_down_at_s": 15.0, "bus_down_s": 1.0,
          "kill_ca_at_s": 10.0, "kill_nav_at_s": 50.0}
"""The fault check (``tests/test_vm_faults.py``): data times (s) of its events.  The cold-atom
emulator is killed early, because its replacement needs minutes of guest time to start (in a guest
on this 2-core host, alone: ``import services.emulators.sensors`` 41 s, the flight's truth ~25 s per minute of
flight; with the other services running, the restart took 181 s of wall time in CI), and the run is
long enough for it to join with margin."""

RUN_TIMEOUT_S = 900
"""Guest seconds any one service process (or ``qhil run``) may take before ``timeout`` ends it with
exit code 124, which the tests report as 'timed out' with what it was."""


def _limit(cmd: str, seconds: int = RUN_TIMEOUT_S) -> str:
    """``cmd`` ended after ``seconds`` (exit 124, then SIGKILL 10 s later if it ignores SIGTERM)."""
    return f"timeout -k 10 {seconds} {cmd}"


def _wait_for(test: str, what: str, limit_s: int) -> str:
    """Shell: poll ``test`` every 0.2 s for up to ``limit_s``; say how long it took, or that it never came."""
    n = limit_s * 5
    return (f"i=0; while ! {test} && [ $i -lt {n} ]; do sleep 0.2; i=$((i+1)); done\n"
            f"if {test}; then echo \"{what} after $((i/5)) s\"; else echo \"TIMEOUT: no {what} after {limit_s} s\"; fi")


def pipeline_body(out: Path, speed: float, duration_s: float, seed: int = 1, mav_port: int = 14561,
                  zenoh_port: int = 7447, extra: str = "", run_args: str = "", limit_s: int = RUN_TIMEOUT_S,
                  after: str = "") -> str:
    """Guest commands: a MAVLink receiver process, ``extra``, then ``qhil run --can socketcan:vcan0 --no-plot``
    (services as processes) with ``run_args`` added, then ``after``.

    Writes into ``out``: ``mavlink.jsonl`` (receiver), ``run/navigator.npz`` and
    ``run/run_solutions.npz`` (the run), ``run.log``, ``run.rc`` (124: it did not end within
    ``limit_s``), ``receiver.rc``.
    """
    run = _limit(f"{PYTHON} -m services.cli.app run --can socketcan:vcan0 --zenoh tcp/127.0.0.1:{zenoh_port} "
                 f"--mavlink udpout:127.0.0.1:{mav_port} --speed {speed} --duration {duration_s} --seed {seed} "
                 f"--out {out}/run --no-plot {run_args}".rstrip(), limit_s)  # no plot: 16 s of matplotlib a run
    return f"""
rm -f /tmp/receiver.ready
{PYTHON} {ROOT}/tests/mavlink_receiver.py --url udpin:127.0.0.1:{mav_port} --out {out}/mavlink.jsonl \\
    --ready /tmp/receiver.ready > {out}/receiver.log 2>&1 &
RX=$!
{_wait_for("[ -e /tmp/receiver.ready ]", "MAVLink receiver ready", 120)}
{extra}
{run} > {out}/run.log 2>&1
echo $? > {out}/run.rc
sleep 1
kill -INT $RX; wait $RX; echo $? > {out}/receiver.rc
{after}
"""


def faults_body(out: Path, duration_s: float, speed: float, seed: int, bus_down_at_s: float, bus_down_s: float,
                kill_ca_at_s: float, kill_nav_at_s: float, mav_port: int = 14562, zenoh_port: int = 7447) -> str:
    """Guest commands of the fault check (``tests/test_vm_faults.py``): ``qhil router``, the navigator with a
    checkpoint, the three emulators (the IMU in classic framing with the bus-down fault) and a MAVLink
    receiver, each its own process; the cold-atom emulator and the navigator SIGKILLed and restarted at
    the given data times; then the bus-down fault without CAP_NET_ADMIN.  Each process's log and exit
    code (``NAME.log``, ``NAME.rc``; 124: timed out) go into ``out``.  The processes that are killed
    (the first navigator and cold-atom emulator) and those stopped with SIGINT at the end (router,
    receiver) run without ``timeout``, so the signal reaches them and not a wrapper."""
    q = f"{PYTHON} -m services.cli.app"
    ep = f"tcp/127.0.0.1:{zenoh_port}"
    common = f"--zenoh {ep} --speed {speed} --duration {duration_s} --seed {seed}"
    nav = (f"{q} navigator --can socketcan:vcan0 {common} --mavlink udpout:127.0.0.1:{mav_port} --rate 10 "
           f"--checkpoint /tmp/nav.ckpt --checkpoint-period 0.5 --out {out}/nav")
    wall = lambda t: int(t / speed)  # noqa: E731  data seconds -> wall seconds after the start
    return f"""
rm -f /tmp/receiver.ready /tmp/nav.ckpt
{PYTHON} {ROOT}/tests/mavlink_receiver.py --url udpin:127.0.0.1:{mav_port} --out {out}/mavlink.jsonl \\
    --ready /tmp/receiver.ready > {out}/receiver.log 2>&1 &
RX=$!
{q} router --zenoh {ep} > {out}/router.log 2>&1 &
ROUTER=$!
{_wait_for(f"grep -q listening {out}/router.log", "Zenoh router listening", 180)}
{nav} > {out}/nav1.log 2>&1 &
NAV=$!
{_limit(f"{q} imu --can socketcan:vcan0 --framing classic {common} --fault imu_bus_down_at_s={bus_down_at_s} "
        f"--fault imu_bus_down_s={bus_down_s}")} > {out}/imu.log 2>&1 &
IMU=$!
{q} cold-atom {common} > {out}/ca1.log 2>&1 &
CA=$!
{_limit(f"{q} altimeter {common}")} > {out}/alt.log 2>&1 &
ALT=$!
{_wait_for("[ -e /tmp/nav.ckpt ]", "run started (the navigator's first checkpoint)", 400)}
T0=$(date +%s)
until_wall() {{ while [ $(( $(date +%s) - T0 )) -lt $1 ]; do sleep 0.2; done; }}
until_wall {wall(kill_ca_at_s)}
kill -KILL $CA; wait $CA; echo "cold-atom killed at $(( $(date +%s) - T0 )) s"
{_limit(f"{q} cold-atom {common}")} > {out}/ca2.log 2>&1 &
CA=$!
until_wall {wall(kill_nav_at_s)}
kill -KILL $NAV; wait $NAV; echo "navigator killed at $(( $(date +%s) - T0 )) s"
{_limit(nav)} > {out}/nav2.log 2>&1
echo $? > {out}/nav2.rc
wait $IMU; echo $? > {out}/imu.rc
wait $CA; echo $? > {out}/ca2.rc
wait $ALT; echo $? > {out}/alt.rc
kill -INT $ROUTER; wait $ROUTER; echo $? > {out}/router.rc
sleep 1
kill -INT $RX; wait $RX; echo $? > {out}/receiver.rc
ip -s link show vcan0
{_limit(f"setpriv --bounding-set=-net_admin {q} imu --can socketcan:vcan0 --duration 5 --fault imu_bus_down_s=1", 300)} \\
    > {out}/nocap.log 2>&1
echo $? > {out}/nocap.rc
"""


FORGERY = {"duration_s": 30.0, "speed": 0.5, "seed": 3, "first": 400, "last": 1600,
           "key_hex": "8f2b61d4a7c03e95b1e6d2a4f07c9b33", "gps_time_origin": "2026-06-01T12:00:00+00:00",
           "timeout_s": 600}
"""The process-mode check of :func:`run_checks` (``tests/test_vm_vcan.py``, ``tests/test_vm_forgery.py``,
``tests/test_vm_run_options.py``): one run of ``qhil run --can socketcan:vcan0 --can-auth-key``, its services
as processes, 30 s of scenario time at 0.5x in CAN FD (6,000 IMU samples, 300 solutions: enough for a rounding
or ordering difference to show against the embedded run), with the hostile node of ``tests/hostile_can_node.py``
(keyed mode) on vcan0 answering genuine samples [first, last), recorded; the run also carries the
process-mode options: a recorder process with ``--log-time receipt``, the navigator's ``--gps-input
--mavlink-vehicle``.  (The same bus without the key is its recording replayed, on the host.)  One run for
what were two checks (a clean equality run and this one): its solutions must equal the clean embedded run
all the same, and every process start costs tens of seconds in the emulated guest."""


def forgery_body(d: Path) -> str:
    """Guest commands of the forgery check (:data:`FORGERY`) into ``d``: the run's files as :func:`pipeline_body`
    writes them, its recording ``run.mcap``, and the node's ``sent.json`` (frames sent by reason),
    ``hostile.log``, ``hostile.rc``.  The key file ``d/imu.key`` (hex) is written here, on the host."""
    f = FORGERY
    key = d / "imu.key"
    key.write_text(f["key_hex"] + "\n")
    node = (f"rm -f /tmp/hostile.ready\n{PYTHON} {ROOT}/tests/hostile_can_node.py --channel vcan0 --mode keyed "
            f"--first {f['first']} --last {f['last']} --out {d}/sent.json --ready /tmp/hostile.ready "
            f"> {d}/hostile.log 2>&1 &\nHOSTILE=$!\n" + _wait_for("[ -e /tmp/hostile.ready ]", "hostile node ready", 120))
    args = (f"--can-auth-key {key} --record {d}/run.mcap --log-time receipt --gps-input --mavlink-vehicle "
            f"--gps-time-origin {f['gps_time_origin']}")
    return pipeline_body(d, f["speed"], f["duration_s"], f["seed"], mav_port=14563, zenoh_port=7448, extra=node,
                         run_args=args, limit_s=f["timeout_s"],
                         after=f"kill -INT $HOSTILE; wait $HOSTILE; echo $? > {d}/hostile.rc")


FLEET = {"vehicles": 2, "duration_s": 10.0, "speed": 0.5, "seed": 21, "timeout_s": RUN_TIMEOUT_S}
"""The fleet check of :func:`run_checks` (``tests/test_vm_fleet.py``): ``qhil run --can socketcan:vcan0 --vehicles 2``,
two aircraft's services as processes (eight, a router and a recorder) on one real vcan0 and one Zenoh router,
recorded, both navigators' MAVLink to one receiver."""


def fleet_body(d: Path) -> str:
    """Guest commands of the fleet check (:data:`FLEET`) into ``d``: the files of :func:`pipeline_body` (a
    navigator's saved run a vehicle, ``run/<vehicle>/navigator.npz``) and the recording ``run.mcap``."""
    f = FLEET
    return pipeline_body(d, f["speed"], f["duration_s"], f["seed"], mav_port=14564, zenoh_port=7449,
                         run_args=f"--vehicles {f['vehicles']} --record {d}/run.mcap", limit_s=f["timeout_s"])


HOSTS = {"duration_s": 20.0, "speed": 0.5, "seed": 31, "cut": {"duration_s": 40.0, "at_s": 8.0, "for_s": 16.0},
         "timeout_s": 600}
"""The three-host check of :func:`run_checks` (``tests/test_vm_hosts.py``): the IMU, the cold-atom sensor and the
navigator on three network namespaces of the guest (qh-imu, qh-ca, qh-nav) joined by veth pairs (10.77.1.0/24
between the IMU's and the navigator's host, 10.77.2.0/24 between the cold-atom's and the navigator's), a
``qhil router`` on each linked router to router with the shipped files of ``services/zenoh-configs/hosts/``
(mutual TLS, a password each, the navigator host's access control), the IMU's CAN a vxcan pair from the IMU's
host to the navigator's.  Two runs: ``equal`` (``duration_s`` of flight) and ``cut`` (``cut.duration_s``,
the cold-atom host's link set down ``cut.at_s`` data seconds into the run for ``cut.for_s`` wall seconds)."""

HOSTS_NET_SH = """
setup_hosts() {
    modprobe veth && modprobe vxcan || return 1
    for h in imu ca nav; do ip netns add qh-$h && ip -n qh-$h link set lo up || return 1; done
    ip link add v-imu type veth peer name v-nav1 && ip link set v-imu netns qh-imu && ip link set v-nav1 netns qh-nav \
      && ip link add v-ca type veth peer name v-nav2 && ip link set v-ca netns qh-ca && ip link set v-nav2 netns qh-nav \
      && ip -n qh-imu addr add 10.77.1.1/24 dev v-imu && ip -n qh-imu link set v-imu up \
      && ip -n qh-nav addr add 10.77.1.2/24 dev v-nav1 && ip -n qh-nav link set v-nav1 up \
      && ip -n qh-ca addr add 10.77.2.1/24 dev v-ca && ip -n qh-ca link set v-ca up \
      && ip -n qh-nav addr add 10.77.2.2/24 dev v-nav2 && ip -n qh-nav link set v-nav2 up \
      && ip link add can-imu type vxcan peer name can-nav && ip link set can-imu netns qh-imu \
      && ip link set can-nav netns qh-nav && ip -n qh-imu link set can-imu mtu 72 up \
      && ip -n qh-nav link set can-nav mtu 72 up || return 1
}
"""
"""Shell function ``setup_hosts``: the three namespaces of :data:`HOSTS`, their veth links and the vxcan CAN pair."""


def hosts_run_body(d: Path, cfg: Path, name: str, duration_s: float, cut: dict | None, mav_port: int) -> str:
    """Guest commands of one run of the three-host check into ``d/name``: the routers, the services and a
    MAVLink receiver on their hosts, each process's log and exit code (``NAME.log``, ``NAME.rc``)."""
    f = HOSTS
    out = d / name
    q = f"env PYTHONPATH={ROOT} {PYTHON} -m services.cli.app"
    common = f"--speed {f['speed']} --duration {duration_s} --seed {f['seed']}"
    ns = {"imu": "ip netns exec qh-imu", "ca": "ip netns exec qh-ca", "nav": "ip netns exec qh-nav"}
    ckpt = f"/tmp/hosts-{name}.ckpt"
    lines = [f"mkdir -p {out}", f"cd {cfg}", f"rm -f /tmp/hosts-rx.ready {ckpt}",
             f"{ns['nav']} {PYTHON} {ROOT}/tests/mavlink_receiver.py --url udpin:127.0.0.1:{mav_port} "
             f"--out {out}/mavlink.jsonl --ready /tmp/hosts-rx.ready > {out}/receiver.log 2>&1 &", "RX=$!",
             _wait_for("[ -e /tmp/hosts-rx.ready ]", "MAVLink receiver ready", 120)]
    # the three routers start together (each is a Python start-up of tens of seconds in the emulated guest): the
    # IMU's and the cold-atom host's keep trying their link to the navigator host's until it listens
    for host in ("nav", "imu", "ca"):
        lines += [f"{ns[host]} {q} router --zenoh-config router-{host}.json5 --zenoh-allow-remote "
                  f"> {out}/router-{host}.log 2>&1 &", f"R_{host.upper()}=$!"]
    for host in ("nav", "imu", "ca"):
        lines.append(_wait_for(f"grep -q listening {out}/router-{host}.log", f"router of the {host} host listening",
                               180))
    services = {
        "nav": (ns["nav"], f"navigator --can socketcan:can-nav --zenoh-config nav-local.json5 --mavlink "
                           f"udpout:127.0.0.1:{mav_port} --checkpoint {ckpt} --out {out}/nav"),
        "alt": (ns["nav"], "altimeter --zenoh-config nav-local.json5"),
        "imu": (ns["imu"], "imu --can socketcan:can-imu --zenoh-config imu-local.json5"),
        "ca": (ns["ca"], "cold-atom --zenoh-config ca-local.json5")}
    for svc, (where, args) in services.items():
        lines += [f"{where} {_limit(f'{q} {args} {common}', f['timeout_s'])} > {out}/{svc}.log 2>&1 &",
                  f"P_{svc.upper()}=$!"]
    if cut is not None:
        wall = lambda t: int(t / f["speed"])  # noqa: E731  data seconds -> wall seconds after the start
        lines += [_wait_for(f"[ -e {ckpt} ]", "run started (the navigator's first checkpoint)", 400),
                  "T0=$(date +%s)",
                  "until_wall() { while [ $(( $(date +%s) - T0 )) -lt $1 ]; do sleep 0.2; done; }",
                  f"until_wall {wall(cut['at_s'])}",
                  'ip -n qh-ca link set v-ca down; echo "cold-atom link down at $(( $(date +%s) - T0 )) s"',
                  f"until_wall {wall(cut['at_s']) + int(cut['for_s'])}",
                  'ip -n qh-ca link set v-ca up; echo "cold-atom link up at $(( $(date +%s) - T0 )) s"']
    for svc in services:
        lines.append(f"wait $P_{svc.upper()}; echo $? > {out}/{svc}.rc")
    for host in ("ca", "imu", "nav"):
        lines.append(f"kill -INT $R_{host.upper()}; wait $R_{host.upper()}; echo $? > {out}/router-{host}.rc")
    lines += ["sleep 1", f"kill -INT $RX; wait $RX; echo $? > {out}/receiver.rc", f"cd {ROOT}"]
    return "\n".join(lines)


def hosts_body(d: Path) -> str:
    """Guest commands of the three-host check (:data:`HOSTS`) into ``d``: the namespaces, then the runs ``equal``
    and ``cut``.  The routers' files are the shipped ones, copied with certificates for the rig (made here, on
    the host, by ``tests/tls_certs.py``) into ``d/cfg``."""
    import shutil
    from tls_certs import make_host_pki
    cfg = d / "cfg"
    shutil.copytree(ROOT / "services" / "zenoh-configs" / "hosts", cfg, dirs_exist_ok=True)
    make_host_pki(cfg / "certs", ("10.77.1.2", "10.77.2.2"))
    f = HOSTS
    return "\n".join([HOSTS_NET_SH,
                      'setup_hosts || { echo "SETUP FAILED: network namespaces, veth or vxcan"; ip -d link; }',
                      "ip -n qh-nav -br addr; ip -n qh-imu -d link show can-imu",
                      hosts_run_body(d, cfg, "equal", f["duration_s"], None, 14566),
                      hosts_run_body(d, cfg, "cut", f["cut"]["duration_s"], f["cut"], 14567)])


CANPLAYER = {"recording": "imu-faults", "gap_ms": 2, "timeout_s": 600}
"""The can-utils check of :func:`run_checks`: ``qhil export-can recordings/RECORDING.mcap --channel
vcan0`` on the host (11,877 FD frames for imu-faults), replayed onto the guest's vcan0 by
``canplayer -t -g GAP_MS`` as is (no interface assignment), received by a python-can listener there.
Needs ``canplayer`` on the host's root filesystem, which the guest sees (``apt-get install
can-utils``; absent: the body says so, rc 77)."""

_CAN_LISTENER = """
import socket, sys, can
out, n, ready = sys.argv[1], int(sys.argv[2]), sys.argv[3]
bus = can.Bus(interface="socketcan", channel="vcan0", fd=True)
bus.socket.setsockopt(socket.SOL_SOCKET, 33, 8 << 20)  # SO_RCVBUFFORCE (root): canplayer outruns a slow guest
open(ready, "w").close()
got = []
while len(got) < n:
    m = bus.recv(30.0)
    if m is None:
        break
    body = ("#%X" % (m.bitrate_switch | m.error_state_indicator << 1) if m.is_fd else "") + m.data.hex().upper()
    got.append(("%08X" if m.is_extended_id else "%03X") % m.arbitration_id + "#" + body)
bus.shutdown()
open(out, "w").write("".join(x + chr(10) for x in got))
"""


def canplayer_body(out: Path, log: Path, gap_ms: int = CANPLAYER["gap_ms"],
                   timeout_s: int = CANPLAYER["timeout_s"]) -> str:
    """Guest commands: a python-can listener on vcan0, then ``canplayer -I LOG -t -g GAP_MS``.

    ``log``: a candump .log exported on the host with ``--channel vcan0``.  Writes into ``out``:
    ``received.txt`` (one ``ID#DATA`` / ``ID##FDATA`` line per frame received, in order: a test compares
    it with the log's lines without their timestamp and interface), ``canplayer.rc`` (77: canplayer
    absent), ``listener.rc``."""
    listener = out / "listener.py"
    return f"""cat > {listener} <<'QHIL_EOF'
{_CAN_LISTENER}
QHIL_EOF
if ! command -v canplayer >/dev/null; then echo "SKIP: canplayer not installed (apt-get install can-utils)"; \\
    echo 77 > {out}/canplayer.rc; else
n=$(grep -c '^(' {log})
{_limit(f"{PYTHON} {listener} {out}/received.txt $n {out}/listener.ready", timeout_s)} &
lpid=$!
{_wait_for(f"[ -e {out}/listener.ready ]", "CAN listener", 300)}
{_limit(f"canplayer -I {log} -t -g {gap_ms}", timeout_s)}; echo $? > {out}/canplayer.rc
wait $lpid; echo $? > {out}/listener.rc
fi"""


GUEST_TIMEOUT_S = 3000
"""Wall seconds one boot running every guest check may take.  Measured on 2-core hosts without KVM: the
project's CI of stop 25 ran ``pytest -m vm`` (the six checks of one boot, then the host-side comparisons)
in 2028 s; a rehearsal on a host that also ran mutation tests reached the hosts check at 2207 s and was
killed at the old limit of 2400 s.  A limit costs nothing while the guest is on time."""


def export_candump(log: Path, recording: str = CANPLAYER["recording"]) -> Path:
    """``qhil export-can`` of a golden recording into ``log`` as candump text for vcan0, on the host."""
    r = subprocess.run([sys.executable, "-m", "services.cli.app", "export-can", str(ROOT / "recordings" / f"{recording}.mcap"),
                        str(log), "--channel", "vcan0"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"export-can for the canplayer check failed: {r.stderr}")
    return log


def run_checks(base: Path, checks: list[str]) -> dict:
    """Boot one guest that runs ``checks`` (of "faults", "canplayer", "forgery", "fleet", "hosts") one after
    the other, each into ``base/NAME``; returns {"stage": Path, "boot": CompletedProcess, "log": guest log text,
    NAME: output directory}.  One boot and one staging for every check of a test session."""
    stage = base / "stage"
    image = prepare_host_caches(stage)
    out = base / "guest"
    out.mkdir(parents=True, exist_ok=True)
    result = {"stage": stage}
    parts = []
    for name in checks:
        d = base / name
        d.mkdir(parents=True, exist_ok=True)
        result[name] = d
        if name == "canplayer":
            body = canplayer_body(d, export_candump(d / "in.log"))
        elif name == "forgery":
            body = forgery_body(d)
        elif name == "fleet":
            body = fleet_body(d)
        elif name == "hosts":
            body = hosts_body(d)
        else:
            body = faults_body(d, **FAULTS)
        parts.append(f'echo "== check {name} at $(( $(date +%s) - t0 )) s"\n{body}\ntouch {d}/done')
    script = write_script(out, "\n".join(parts) + "\ntrue", stage)
    boot_result = boot(script, base, timeout_s=GUEST_TIMEOUT_S, disk=image)
    result["boot"] = boot_result
    log = out / "guest.log"
    result["log"] = log.read_text() if log.exists() else boot_result.stdout[-3000:]
    return result


def finished_run(run: dict, name: str, limit_s: int = RUN_TIMEOUT_S) -> Path:
    """The output directory of check ``name``'s :func:`pipeline_body` run, asserted to have finished: the check
    done, ``qhil run`` (given ``limit_s`` guest seconds) and the MAVLink receiver exited 0."""
    unfinished = check_finished(run, name)
    assert unfinished is None, unfinished
    out = run[name]
    run_log = (out / "run.log").read_text()
    rc = (out / "run.rc").read_text().strip()
    assert rc != "124", f"qhil run ({name} check) did not end within {limit_s} s in the guest:\n{run_log}"
    assert rc == "0", run_log
    assert (out / "receiver.rc").read_text().strip() == "0", (out / "receiver.log").read_text()
    return out


def check_finished(run: dict, name: str) -> str | None:
    """Why check ``name`` of :func:`run_checks` did not run to its end (the guest log and vng's stderr), or None."""
    if (run[name] / "done").exists():
        return None
    return f"guest check {name!r} did not finish:\n{run['log'][-4000:]}\n{run['boot'].stderr[-3000:]}"


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--collect":
        _collect(sys.argv[2], sys.argv[3])
    else:
        sys.exit("usage: vm_harness.py --collect LISTING WARM_OUT_DIR")
