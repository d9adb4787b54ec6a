"""``hil chaos SCENARIO --runs N --seed S``: a seeded fault campaign.

Each run draws one fault from the seed — its kind (of ``--faults``), the node, key or payload
it hits, its time and length, and the clock (``--clock mixed`` alternates wall and lockstep) —
runs the rig with it, and holds the run to the shared invariants (hil/campaign/expect.py) with
what a drawn fault lets one state: only the node a kill or stop hit may be named failed (a
killed one must be), a second driver on the bus must raise ``bus_conflict`` and nothing else
may. The run's own ``scenario.toml`` (the resolved scenario with its ``[[fault]]`` and
``[expect]``) reproduces it exactly: ``hil test OUT/run-007/scenario.toml``. ``chaos.json``
has every run: what was drawn, the verdict, the broken invariants with their evidence.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path
from typing import Any, Callable

from hil.campaign.runner import CaseResult, run_scenario
from hil.scenario.faults import (
    DRAWN_KINDS,
    FAULT_KINDS,
    GARBAGE_KEYS,
    NODES,
    PAYLOADS,
    RESTARTABLE,
    SENSORS,
)

__all__ = ["draw", "chaos", "CLOCKS"]

CLOCKS = ("mixed", "wall", "lockstep")
EARLIEST = 3.0  # s: a fault comes after the rig is flying ...
TAIL = 6.0  # ... and this long before the end, so what follows it is recorded


def draw(seed: int, i: int, kinds: tuple[str, ...], duration: float, clock: str
         ) -> dict[str, Any]:
    """The fault and the clock of run ``i`` of campaign ``seed``: a pure function of both."""
    rng = random.Random(f"hil-chaos:{seed}:{i}")
    kind = rng.choice(kinds)
    t = round(rng.uniform(EARLIEST, max(EARLIEST, duration - TAIL)), 2)
    f: dict[str, Any] = {"t": t, "kind": kind}
    if kind == "kill":
        f["node"] = rng.choice(NODES)
    elif kind == "stop":
        f["node"] = rng.choice(NODES)
        f["duration"] = round(rng.uniform(0.5, 3.0), 2)
    elif kind == "restart":
        f["node"] = rng.choice(RESTARTABLE)
    elif kind in ("garbage", "flood"):
        f["key"] = rng.choice(GARBAGE_KEYS)
        f["rate"] = float(rng.choice((20, 50, 100) if kind == "garbage" else (100, 200, 500)))
        f["duration"] = round(rng.uniform(0.5, 2.0), 2)
    elif kind == "sensor":
        f["sensor"] = rng.choice(SENSORS)
        f["duration"] = round(rng.uniform(0.3, 3.0), 2)
    elif kind == "bus_down":
        f["duration"] = round(rng.uniform(0.2, 2.0), 2)
    else:
        f["payload"] = rng.choice(PAYLOADS)
        # junk is a burst (about 20 to 70 % of a 500 kbit/s bus); the rest another node's pace
        f["rate"] = float(rng.choice((1000, 2000, 4000) if f["payload"] == "junk"
                                     else (20, 50, 100)))
        f["duration"] = round(rng.uniform(0.2, 1.5), 2)
    run_clock = clock if clock != "mixed" else ("wall", "lockstep")[i % 2]
    return {"clock": run_clock, "fault": f}


def chaos(scenario: str, runs: int, seed: int, out: Path, kinds: tuple[str, ...] = DRAWN_KINDS,
          clock: str = "mixed", duration: float = 30.0, overrides: dict[str, Any] | None = None,
          on_result: Callable[[int, dict[str, Any], CaseResult], None] | None = None
          ) -> dict[str, Any]:
    from hil.scenario.files import merge_overrides
    from hil.scenario.loader import load_scenario

    if runs < 1:
        raise ValueError(f"--runs must be >= 1, got {runs}")
    bad = sorted(set(kinds) - set(FAULT_KINDS))
    if bad or not kinds:
        raise ValueError(f"--faults takes kinds of {', '.join(FAULT_KINDS)}, got "
                         f"{', '.join(bad) or 'none'}")
    if clock not in CLOCKS:
        raise ValueError(f"--clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    if not duration >= EARLIEST + TAIL:
        raise ValueError(f"--duration must be at least {EARLIEST + TAIL:g} s, got {duration!r}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    rows = []
    for i in range(runs):
        d = draw(seed, i, kinds, duration, clock)
        f = d["fault"]
        over = merge_overrides(dict(overrides or {}), {
            "run": {"name": f"chaos-{seed}-{i:03d}", "duration": duration, "mode": "launch"},
            "rig": {"clock": d["clock"]}, "fault": [f],
            "expect": {"failures": "faulted",
                       "bus_conflict": f.get("payload") == "second_driver"}})
        scn = load_scenario(scenario, over)
        run_dir = out / f"run-{i:03d}"
        res = run_scenario(scn, run_dir, CaseResult(run_dir / "scenario.toml", run_dir.name),
                           time.monotonic())
        row = {"i": i, "clock": d["clock"], "fault": f, "ok": res.ok, "error": res.error,
               "broken": [{"name": c.name, "evidence": c.evidence} for c in res.checks
                          if not c.ok],
               "seconds": round(res.seconds, 2), "scenario_file": str(run_dir / "scenario.toml")}
        rows.append(row)
        if on_result is not None:
            on_result(i, row, res)
    report = {"scenario": str(scenario), "seed": seed, "runs": runs, "kinds": list(kinds),
              "clock": clock, "duration_s": duration,
              "broken_runs": sum(1 for r in rows if not r["ok"]),
              "seconds": round(time.monotonic() - t0, 1), "results": rows}
    (out / "chaos.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
