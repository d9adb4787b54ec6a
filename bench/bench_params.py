"""Benchmark of the parameter service (issue 5): `python bench/bench_params.py [--n 1000]`.

A real controller node (`hil node controller`, its own process) and a client in this process,
over Zenoh on loopback: round trip of a validated atomic multi-set (K_y, K_psi: the Hurwitz
check runs on every set), of a get, and of a refused set (unstable gains), p50/p99/max.
Target: set round trip p99 <= 20 ms.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import pct as _pct  # noqa: E402
from _report import write_section

from hil.params.client import ParamClient  # noqa: E402
from hil.scenario.loader import load_scenario  # noqa: E402
from hil.testing import as_sets, isolated_rig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    args = ap.parse_args()
    rig = isolated_rig("bench-params")
    node = subprocess.Popen([sys.executable, "-m", "hil", "node", "controller", "figure8",
                             "--duration", "600", *sum((["--set", s] for s in as_sets(rig)), [])],
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    load0 = os.getloadavg()[0]
    try:
        scn = load_scenario("figure8", {"rig": rig})
        with ParamClient(scn.rig, timeout=5.0) as c:
            end = time.monotonic() + 30
            while True:
                try:
                    c.get("controller")
                    break
                except Exception:
                    if time.monotonic() > end:
                        raise
                    time.sleep(0.1)
            sets, gets, refused = [], [], []
            for i in range(args.n):
                t0 = time.perf_counter()
                r = c.set("controller", {"K_y": 0.2 + 1e-4 * (i % 100), "K_psi": 1.08})
                sets.append(time.perf_counter() - t0)
                assert r["outcome"] == "accepted", r
                t0 = time.perf_counter()
                c.get("controller", ["K_y"])
                gets.append(time.perf_counter() - t0)
                if i % 10 == 0:
                    t0 = time.perf_counter()
                    r = c.set("controller", {"K_y": 0.3, "K_r": -1.0})
                    refused.append(time.perf_counter() - t0)
                    assert r["outcome"] == "refused"
    finally:
        node.terminate()
        node.wait(timeout=10)
    load1 = os.getloadavg()[0]
    ms = 1e3
    rows = "\n".join(
        f"| {name} | {len(xs)} | {_pct(xs, .5) * ms:.2f} ms | {_pct(xs, .99) * ms:.2f} ms | "
        f"{max(xs) * ms:.2f} ms | {target} |"
        for name, xs, target in (("set K_y, K_psi (accepted)", sets, "p99 <= 20 ms"),
                                 ("get one value", gets, ""),
                                 ("set unstable gains (refused, poles named)", refused, "")))
    body = f"""
A `hil node controller` process and a client (`hil.params.client.ParamClient`) in the
benchmark process, Zenoh peer-to-peer on loopback; every set is validated (types, ranges, the
three characteristic polynomials' poles), applied under the step lock, versioned and
published as an audit event before the reply. 1-minute load average {load0:.2f} at the start,
{load1:.2f} at the end.

| request | n | p50 | p99 | max | target |
|---|---|---|---|---|---|
{rows}

Reproduce: `python bench/bench_params.py`.
"""
    print(body)
    write_section("params", "Parameter service (`hil param`)", body)


if __name__ == "__main__":
    main()
