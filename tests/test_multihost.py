"""The rig split over two "hosts": the plant in one network namespace, the controller, driver
and devices in another, joined only by a veth pair this test creates (10.231.x.y/30, a range
that exists only inside these namespaces) and always removes. docs/multihost.md is the recipe.

- Zenoh: the plant listens on its veth address and connects to nobody; each vehicle-side node
  listens on 127.0.0.1 (its usual port) and connects to the plant's address and its local
  peers; gossip off. Multicast scouting stays off (the rig's config loader forces it).
- CAN: driver and devices share namespace B's interface-local ff01:: group, hop limit 0. In a
  fresh namespace that needs a non-loopback interface that is up with a usable IPv6 link-local
  address (the kernel then installs ``multicast ff00::/8 dev <veth> table local``): here the
  veth, with duplicate address detection off so the address is usable at once. A route on
  ``lo`` does not do: hop-limit-0 multicast sent on a loopback device is discarded.

Skipped with the reason when network namespaces cannot be created (not root, no iproute2,
EPERM in a container).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.testing import free_udp_port, wait_for
from hil.transport.can.config import unique_udp_channel
from hil.transport.topics import NODES

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
PORT = 7450  # the namespaces are fresh: the rig's default ports are free in them
SIM_S = 15  # simulated (= wall) seconds the plant runs
B_NODES = ("controller", "driver", "devices")

pytestmark = pytest.mark.slow  # the rig's four nodes as processes in two namespaces


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10.0)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


class Netns:
    """Two namespaces and a veth pair, created here and removed in ``close`` (idempotent)."""

    def __init__(self) -> None:
        pid = os.getpid()
        self.a, self.b = f"hilA-{pid}", f"hilB-{pid}"
        self.va, self.vb = f"vhA{pid % 10**7}", f"vhB{pid % 10**7}"  # <= 15 characters
        x, y = (pid >> 6) % 256, (pid % 64) * 4
        self.addr_a, self.addr_b = f"10.231.{x}.{y + 1}", f"10.231.{x}.{y + 2}"
        self.made: list[str] = []

    def create(self) -> None:
        if shutil.which("ip") is None:
            pytest.skip("multi-host test needs iproute2 ('ip' not found)")
        r = _ip("netns", "add", self.a, check=False)
        if r.returncode != 0:
            pytest.skip(f"cannot create a network namespace here (needs root / CAP_SYS_ADMIN): "
                        f"{r.stderr.strip()}")
        self.made.append(self.a)
        try:
            _ip("netns", "add", self.b)
            self.made.append(self.b)
            r = _ip("link", "add", self.va, "type", "veth", "peer", "name", self.vb, check=False)
            if r.returncode != 0:
                raise _Skip(f"cannot create a veth pair here: {r.stderr.strip()}")
            _ip("link", "set", self.va, "netns", self.a)
            _ip("link", "set", self.vb, "netns", self.b)
            for ns, dev, addr in ((self.a, self.va, self.addr_a), (self.b, self.vb, self.addr_b)):
                _ip("-n", ns, "link", "set", "lo", "up")
                # DAD off before the link comes up: its IPv6 link-local address (which the
                # ff01:: bus needs for sending) is usable at once instead of after ~1-2 s
                _ip("netns", "exec", ns, "sh", "-c",
                    f"echo 0 > /proc/sys/net/ipv6/conf/{dev}/accept_dad")
                _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
        except _Skip as e:
            self.close()
            pytest.skip(str(e))
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        if shutil.which("ip") is None:
            return
        for ns in reversed(self.made):
            _ip("netns", "del", ns, check=False)  # takes the veth end inside it along
        self.made = []
        if _ip("link", "show", self.va, check=False).returncode == 0:  # never moved
            _ip("link", "del", self.va, check=False)


class _Skip(Exception):
    pass


def _stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM what this test started (by PID), SIGKILL after a grace period."""
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
    end = time.monotonic() + 8.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5.0)


@pytest.fixture
def netns():
    n = Netns()
    try:
        n.create()
        yield n
    finally:
        n.close()


def _tail(path: Path, n: int = 15) -> str:
    try:
        return f"--- {path.name}\n" + "\n".join(path.read_text().splitlines()[-n:])
    except OSError:
        return f"--- {path.name}: (none)"


def test_plant_and_vehicle_in_two_namespaces(netns, tmp_path):
    plant_ep = f"tcp/{netns.addr_a}:{PORT}"
    local = {n: f"tcp/127.0.0.1:{PORT + i}" for i, n in enumerate(NODES) if n != "plant"}
    channel, can_port = unique_udp_channel("multihost"), free_udp_port()
    can = f'rig.can={{channel="{channel}", port={can_port}}}'
    # gossip off: the mesh is explicit, and the plant never hears of loopback locators
    gossip = ["--set", "rig.zenoh.scouting/gossip/enabled=false"]
    common = ["--set", "rig.clock=wall", "--set", can, *gossip]
    procs: list[subprocess.Popen] = []
    by_name: dict[str, subprocess.Popen] = {}
    logs = {}

    def start(ns: str, name: str, args: list[str]) -> subprocess.Popen:
        logs[name] = tmp_path / f"{name}.log"
        with open(logs[name], "wb") as log:
            p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "hil.cli",
                                  *args], stdout=log, stderr=subprocess.STDOUT, env=ENV,
                                 cwd=ROOT)
        procs.append(p)
        by_name[name] = p
        return p

    cmds: dict[str, list[str]] = {}
    try:
        # namespace B ("the vehicle computer"): listen on 127.0.0.1 as usual, connect to the
        # plant's address and to the other local nodes
        for name in B_NODES:
            connect = [plant_ep] + [e for n, e in local.items() if n != name]
            cmds[name] = ["node", name, "figure8", "--duration", "45", *common,
                          "--set", f"rig.zenoh.connect/endpoints={json.dumps(connect)}"]
            start(netns.b, name, cmds[name])
        # namespace A ("the plant PC"): listen on the veth address only, connect to nobody
        cmds["plant"] = ["node", "plant", "figure8", *common, "--set", f"run.duration={SIM_S}",
                         "--set", f"rig.zenoh_host={netns.addr_a}",
                         "--set", "rig.zenoh.connect/endpoints=[]"]
        plant = start(netns.a, "plant", cmds["plant"])
        # a listener on the same CAN group in namespace A: interface-local frames stay in B
        # (and the same listener in B, as the control that it would hear them)
        probes = {ns: subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-c", _CAN_PROBE, channel,
             str(can_port), "8"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=ENV, cwd=ROOT) for ns in (netns.a, netns.b)}
        procs.extend(probes.values())

        # `hil status` inside namespace B, connected to all four, run again (each a 2 s
        # window) until it sees the whole rig: Python start-up of five processes on two cores
        # takes a few seconds
        status_cmd = ["status", "figure8", "--json", "--duration", "2", *gossip, "--set",
                      f"rig.zenoh.connect/endpoints={json.dumps([plant_ep, *local.values()])}"]
        cmds["status"] = status_cmd
        snap: dict = {}

        def context() -> str:
            return json.dumps(snap, indent=1, default=str)[:4000] + "\n" + \
                "\n".join(_tail(p) for p in logs.values())

        def status_sees_the_rig() -> bool:
            r = subprocess.run(["ip", "netns", "exec", netns.b, sys.executable, "-m", "hil.cli",
                                *status_cmd], capture_output=True, text=True, timeout=30.0,
                               env=ENV, cwd=ROOT)
            assert r.returncode in (0, 1), r.stderr
            snap.clear()
            snap.update(json.loads(r.stdout))
            tp = snap["topics"]
            if set(NODES) <= set(snap["nodes_alive"]) and tp["plant/nav"]["rate_hz"] > 5 \
                    and tp["controller/command"]["rate_hz"] > 5 \
                    and tp["driver/feedback"]["rate_hz"] > 0 \
                    and all(snap["nodes"][n]["diag"] for n in NODES):
                return True
            assert plant.poll() is None, "plant ended before status saw the rig"
            return False

        try:
            wait_for(status_sees_the_rig, 60.0, "hil status to see all four nodes and their "
                     "topics flowing", poll=0.0)
        except AssertionError as e:
            raise AssertionError(f"{e}\n{context()}") from None
        ctx = context()
        tp = snap["topics"]
        assert set(NODES) <= set(snap["nodes_alive"]), ctx
        assert tp["plant/nav"]["rate_hz"] > 5 and not tp["plant/nav"]["stale"], ctx
        assert tp["controller/command"]["rate_hz"] > 5 and not tp["controller/command"]["stale"]
        assert tp["driver/applied"]["rate_hz"] > 5, ctx
        assert tp["driver/feedback"]["rate_hz"] > 0, ctx
        assert snap["decode_errors"] == 0, ctx
        assert snap["speed"] == pytest.approx(1.0, abs=0.3), ctx  # wall clock, scale 1
        diag = {n: snap["nodes"][n]["diag"] for n in NODES}
        assert all(diag.values()), ctx
        # from the plant's side (namespace A): the feedback computed in B arrived over the veth
        assert diag["plant"]["counters"].get("rx.driver/feedback", 0) > 0, ctx
        assert diag["plant"]["state"] == "active", ctx
        # the CAN bus works inside B between driver and devices
        assert diag["driver"]["stats"].get("bus.frames_received", 0) > 0, ctx
        assert diag["devices"]["stats"].get("bus.frames_received", 0) > 0, ctx
        assert diag["controller"]["counters"].get("rx.plant/nav", 0) > 0, ctx

        # the plant runs its SIM_S seconds and exits 0 by itself
        rc = plant.wait(timeout=SIM_S + 20.0)
        assert rc == 0, "\n".join(_tail(p) for p in logs.values())
        heard = {}
        for ns, probe in probes.items():
            out, err = probe.communicate(timeout=15.0)
            assert probe.returncode == 0, err
            heard[ns] = json.loads(out)["frames"]
        assert heard[netns.b] > 0, heard  # the control: the probe does hear the bus in B
        assert heard[netns.a] == 0, f"CAN frames of namespace B reached namespace A: {heard}"
        for name in B_NODES:
            assert by_name[name].poll() is None, f"{name} died\n" + ctx
    finally:
        _stop(procs)
        (tmp_path / "commands.json").write_text(json.dumps(cmds, indent=1))


# counts frames on the bus in its namespace for argv[3] seconds; prints {"frames": n}
_CAN_PROBE = """
import json, sys, time
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusConfig
bus = open_bus(BusConfig.from_dict({"channel": sys.argv[1], "port": int(sys.argv[2]),
                                    "pace": False}))
n, end = 0, time.monotonic() + float(sys.argv[3])
with bus:
    while time.monotonic() < end:
        if bus.recv(0.1) is not None:
            n += 1
print(json.dumps({"frames": n}))
"""
