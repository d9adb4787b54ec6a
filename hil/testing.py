"""Helpers for tests that run the rig: ports that cannot race, and a CAN group per run.

Ports come from :func:`reserve_ports`: a block of consecutive ports *below* the kernel's
ephemeral range (``/proc/sys/net/ipv4/ip_local_port_range``), so no connecting socket of any
process can be handed one of them, held by an advisory lock file per port for the life of the
process that reserved it, so two test runs on one host never share a port, and checked free by
binding each port (TCP on 127.0.0.1, UDP on ``::``) before it is handed over. What remains is
a process that explicitly binds one of those ports itself; the check catches one that already
has.
"""

from __future__ import annotations

import fcntl
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any, Callable, Mapping, TypeVar

from hil.transport.can.config import unique_udp_channel

__all__ = ["reserve_ports", "free_tcp_base", "free_udp_port", "isolated_rig", "as_sets",
           "wait_for", "process_gone", "can_flood", "DaskCluster"]

T = TypeVar("T")

LOCK_DIR = Path(tempfile.gettempdir()) / "auv-hil-ports"
LOWEST = 20000  # ports below this are left to services
_HELD: list[IO[str]] = []  # lock files of this process's blocks (released at exit)


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default, and the IANA range starts at 49152


def _bindable(port: int) -> bool:
    for family, kind, addr in ((socket.AF_INET, socket.SOCK_STREAM, "127.0.0.1"),
                               (socket.AF_INET6, socket.SOCK_DGRAM, "::")):
        with socket.socket(family, kind) as s:
            try:
                s.bind((addr, port))
            except OSError:
                return False
    return True


def reserve_ports(n: int = 1, tries: int = 500) -> int:
    """The first of ``n`` consecutive ports reserved for this process (TCP and UDP)."""
    top = _ephemeral_low() - n
    if top <= LOWEST:
        raise RuntimeError(f"no room below the ephemeral port range for {n} ports")
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    rng = random.Random(os.getpid() ^ id(_HELD))
    for _ in range(tries):
        base = rng.randrange(LOWEST, top)
        locks = _lock_ports(range(base, base + n))  # every port its own lock: blocks of
        if locks is None:  # any sizes, in any process, never share a port
            continue
        if all(_bindable(base + i) for i in range(n)):
            _HELD.extend(locks)  # held until this process exits
            return base
        for lock in locks:
            lock.close()
    raise RuntimeError(f"no free block of {n} ports found in {tries} tries")


def _lock_ports(ports: range) -> list[IO[str]] | None:
    """An advisory lock on each port (all of them, or none and None)."""
    held: list[IO[str]] = []
    for port in ports:
        lock = open(LOCK_DIR / f"port-{port}.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            for h in held:
                h.close()
            return None
        held.append(lock)
    return held


def free_tcp_base(n: int = 4) -> int:
    """A base port with ``n`` consecutive ports reserved (the rig's Zenoh ports)."""
    return reserve_ports(n)


def free_udp_port() -> int:
    """One port reserved (a udp_multicast CAN bus)."""
    return reserve_ports(1)


def isolated_rig(seed: object = None) -> dict:
    """``rig`` overrides giving a run its own Zenoh ports and CAN group (parallel-safe)."""
    return {"zenoh_port": free_tcp_base(4),
            "can": {"channel": unique_udp_channel(seed), "port": free_udp_port()}}


def as_sets(rig: dict) -> list[str]:
    """The same overrides as ``--set`` arguments for ``hil launch`` / ``hil node``."""
    return [f"rig.zenoh_port={rig['zenoh_port']}", f"rig.can.channel=\"{rig['can']['channel']}\"",
            f"rig.can.port={rig['can']['port']}"]


def wait_for(check: Callable[[], T], timeout: float, what: str, poll: float = 0.05) -> T:
    """``check()``'s first truthy value; an AssertionError naming ``what`` if none comes
    within ``timeout`` s (a deadline for a machine 2-3x slower than this one, not a pace)."""
    end = time.monotonic() + timeout
    while True:
        v = check()
        if v:
            return v
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll)


def process_gone(pid: int) -> bool:
    """True once ``pid`` has exited (a zombie counts as gone) or been reaped.

    A process reaped between opening ``/proc/PID/stat`` and reading it makes the read fail
    with ESRCH (ProcessLookupError), not FileNotFoundError: both mean gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (FileNotFoundError, ProcessLookupError):
        return True


def can_flood(can: Mapping[str, Any], load: float, seconds: float, seed: int = 0,
              avoid: Callable[[int], bool] | None = None) -> dict[str, float]:
    """Junk on a rig's CAN bus: random standard-id frames (random length and payload) sent
    back to back at ``load`` x the bus's bitrate for ``seconds``, none on an id ``avoid``
    says is the rig's own (by default the ids of the rig's DBC). Returns what was sent:
    ``frames``, ``bits``, ``seconds`` and the ``load`` achieved (a fraction of the bitrate).
    Bounded: it stops after ``seconds`` whatever the pace. Run it in its own process for a
    load the sender's Python must keep up with (about 7,000 frames/s at 1 Mbit/s)."""
    from drivers.bustiming import frame_bits
    from hil.transport.can.bus import open_bus
    from hil.transport.can.config import BusConfig

    if not 0.0 < load <= 1.0:
        raise ValueError(f"load must be in (0, 1], got {load!r}")
    if avoid is None:
        from drivers.codec import load_database

        ids = {m.frame_id for m in load_database().messages}

        def avoid(i: int) -> bool:
            return i in ids

    base = BusConfig.from_dict(dict(can))
    rng = random.Random(seed)
    pool = [i for i in range(0x800) if not avoid(i)]
    bits = frames = 0
    # paced at load x the bitrate: the sender's own share of the bus
    with open_bus(BusConfig.from_dict({**dict(can), "bitrate": max(
            10_000, int(base.bitrate * load)), "pace": True})) as bus:
        t0 = time.monotonic()
        end = t0 + seconds
        while time.monotonic() < end:
            ident = rng.choice(pool)
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
            bus.send(ident, data, False)
            bits += frame_bits(ident, data, False)
            frames += 1
        took = time.monotonic() - t0
    return {"frames": frames, "bits": bits, "seconds": took,
            "load": bits / took / base.bitrate if took > 0 else 0.0}


class DaskCluster:
    """A Dask scheduler and named workers on 127.0.0.1, each a process of the distributed
    package's own CLI (``dask scheduler``, ``dask worker --no-nanny``, one thread each), with
    their logs in ``tmp``; ended by PID (:meth:`stop`, :meth:`close`)."""

    def __init__(self, tmp: Path, config: Mapping[str, str] | None = None) -> None:
        """``config``: Dask settings of the scheduler, as DASK_* environment variables
        (``{"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}``)."""
        self.tmp = tmp
        self.port = reserve_ports(1)
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._client: Any = None
        self._start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                  "--no-dashboard"], {**os.environ, **(config or {})})

    def _start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        # `python -m dask ...` from the log folder: -m puts the working directory first on
        # sys.path, which must not be a checkout other than the one the worker is given
        log = open(self.tmp / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "dask", *argv], stdout=log,
                                            stderr=subprocess.STDOUT, env=env, cwd=self.tmp,
                                            start_new_session=True)
        log.close()

    @property
    def client(self) -> Any:
        """A client of the scheduler (made once, when first asked for)."""
        from distributed import Client

        if self._client is None:
            self._client = wait_for(lambda: self._try_client(Client), 60.0,
                                    f"the scheduler at {self.address}")
        return self._client

    def _try_client(self, Client: Any) -> Any:
        try:
            return Client(self.address, timeout="2s", set_as_default=False)
        except (OSError, TimeoutError):
            return None

    def add_worker(self, name: str, pythonpath: str | Path | None = None) -> None:
        """Start worker ``name`` (with ``pythonpath`` first on its path) and wait until the
        scheduler has it."""
        env = dict(os.environ)
        if pythonpath is not None:
            env["PYTHONPATH"] = str(pythonpath)
        self._start(name, ["worker", self.address, "--host", "127.0.0.1", "--nthreads", "1",
                           "--no-nanny", "--no-dashboard", "--name", name, "--death-timeout",
                           "60"], env)
        wait_for(lambda: name in self.workers(), 60.0, f"worker {name} at the scheduler")

    def workers(self) -> dict[str, str]:
        """Worker name -> address, as the scheduler knows them now."""
        info = self.client.scheduler_info(n_workers=-1)["workers"]
        return {str(w.get("name")): a for a, w in info.items()}

    def stop(self, name: str, sig: int = signal.SIGTERM) -> None:
        _end(self.procs.pop(name), sig)
        if name != "scheduler" and self._client is not None:
            wait_for(lambda: name not in self.workers(), 60.0, f"{name} gone from the scheduler")

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        for name in [n for n in self.procs if n != "scheduler"] + ["scheduler"]:
            if name in self.procs:
                _end(self.procs.pop(name), signal.SIGTERM)


def _end(p: "subprocess.Popen[bytes]", sig: int) -> None:
    """Signal a process this module started (by its PID) and reap it; SIGKILL after 30 s."""
    if p.poll() is None:
        os.kill(p.pid, sig)
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
