"""Helpers for tests that run the rig: isolated ports and CAN groups per run."""

from __future__ import annotations

import random
import socket

from hil.transport.can.config import free_port, unique_udp_channel

__all__ = ["free_tcp_base", "isolated_rig"]


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_tcp_base(n: int = 4, tries: int = 200) -> int:
    """A base port with ``n`` consecutive free TCP ports on 127.0.0.1."""
    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 60000 - n)
        if all(_tcp_free(base + i) for i in range(n)):
            return base
    raise RuntimeError("no free port range found")


def isolated_rig(seed: object = None) -> dict:
    """``rig`` overrides giving a run its own Zenoh ports and CAN group (parallel-safe)."""
    return {"zenoh_port": free_tcp_base(4),
            "can": {"channel": unique_udp_channel(seed), "port": free_port()}}


def as_sets(rig: dict) -> list[str]:
    """The same overrides as ``--set`` arguments for ``hil launch`` / ``hil node``."""
    return [f"rig.zenoh_port={rig['zenoh_port']}", f"rig.can.channel=\"{rig['can']['channel']}\"",
            f"rig.can.port={rig['can']['port']}"]
