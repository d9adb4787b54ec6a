"""Guidance and DVL-loss benchmark (issue 19): the acceptance cases, in ``hil sim``.

`python bench/bench_guidance.py [--seeds 32] [--no-doc]`

Each case runs with the controller as shipped and against an anchor measured in the same run:
the DVL cases against ``controller.dvl_outage_s = 0.5`` (hold, then neutral after 5 samples:
the controller's behaviour before dead reckoning), the current case against ``fixed`` timing.
Both attitude forms. Writes the section "Guidance and DVL loss" of docs/benchmarks.md.

1. ``hil sweep figure8 --seeds N`` with DVL dropouts (rate 0.02/s, mean 2 s): diverged runs
   and the total RMS p50 / p95 / max.
2. ``scenarios/tests/dvl-lost-30s.toml`` (the DVL gone from t = 60 to 90 s), seeds 1-4: total
   RMS, max error, and when the error is back under 0.5 m for good after the DVL returns.
3. Started 20 m to the side and 10 m behind the path, 120 s, ``fixed`` and ``wait``: the most
   the heading turned away from the path's (unwrapped: a full circle is 360) and when the
   error came under 0.5 m for good.
4. The 0.1 m/s current toward 135 deg, seeds 1-3: total RMS with ``fixed`` and ``wait``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import pct, write_section  # noqa: E402

from hil.results.metrics import path_frame_errors  # noqa: E402
from hil.scenario.loader import load_scenario  # noqa: E402
from hil.sim.runner import run  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FORMS = ("flight_path", "paper")
DROPOUTS = {"dvl_dropout_rate": 0.02, "dvl_dropout_mean": 2.0}
OLD = {"dvl_outage_s": 0.5}  # the anchor: hold 5 samples, then neutral
OFFSET = [-21.2132, 7.0711, 0.0]  # 10 m behind, 20 m to starboard of the start (heading 45)


def _under_from(t: np.ndarray, e: np.ndarray, bound: float, after: float) -> float:
    """The time from which the error stays under ``bound`` (after ``after``; inf: never)."""
    m = t >= after
    ts, es = t[m], e[m]
    above = np.nonzero(es >= bound)[0]
    if not above.size:
        return after
    return float(ts[above[-1] + 1]) if above[-1] + 1 < ts.size else math.inf


def _errors(cols) -> np.ndarray:
    return np.linalg.norm(path_frame_errors(cols), axis=1)


def _sim(name: str | Path, over: dict) -> tuple[dict, dict]:
    r = run(load_scenario(name, over))
    return r.summary, r.columns


def _fmt(v: float) -> str:
    return "never" if v == math.inf else f"{v:.1f} s"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--no-doc", action="store_true", help="print only")
    args = ap.parse_args()
    out = []

    out.append(f"**DVL dropouts** (`sensors.dvl_dropout_rate = 0.02`, mean 2 s), `figure8`, "
               f"seeds 1-{args.seeds}: runs diverged, total RMS p50 / p95 / max [m]\n")
    out.append("| form | dead reckoning | anchor: hold, then neutral |\n|---|---|---|")
    for form in FORMS:
        row = [form]
        for extra in ({}, OLD):
            tot, div = [], 0
            for seed in range(1, args.seeds + 1):
                s, _ = _sim("figure8", {"run": {"seed": seed}, "sensors": DROPOUTS,
                                        "controller": {"attitude": form, **extra}})
                div += bool(s["diverged"])
                if not s["diverged"]:
                    tot.append(s["table1_rms_m"]["total"])
            row.append(f"{div} diverged; {pct(tot, 0.5):.3f} / {pct(tot, 0.95):.3f} / "
                       f"{max(tot) if tot else math.nan:.3f}")
        out.append("| " + " | ".join(row) + " |")

    out.append("\n**A 30 s DVL outage** (`scenarios/tests/dvl-lost-30s.toml`: gone from 60 to "
               "90 s), seeds 1-4: total RMS, max error, under 0.5 m for good from\n")
    out.append("| form | dead reckoning | anchor: hold, then neutral |\n|---|---|---|")
    f = ROOT / "hil" / "scenarios" / "tests" / "dvl-lost-30s.toml"
    for form in FORMS:
        row = [form]
        for extra in ({}, OLD):
            cells = []
            for seed in (1, 2, 3, 4):
                s, c = _sim(f, {"run": {"seed": seed},
                                "controller": {"attitude": form, **extra}})
                back = _under_from(c["t"], _errors(c), 0.5, 90.0)
                cells.append(f"{s['table1_rms_m']['total']:.3f} m, max {s['max_error_m']:.2f}"
                             f" m, {_fmt(back)}" + (" (diverged)" if s["diverged"] else ""))
            row.append("; ".join(cells))
        out.append("| " + " | ".join(row) + " |")

    out.append("\n**Far off the path**: `figure8` started 20 m to the side and 10 m behind "
               "(`initial.offset = [-21.21, 7.07, 0]`), 120 s: the most the heading turned away "
               "from the path's (unwrapped), the error under 0.5 m for good from\n")
    out.append("| form | fixed | wait |\n|---|---|---|")
    for form in FORMS:
        row = [form]
        for timing in ("fixed", "wait"):
            s, c = _sim("figure8", {"run": {"duration": 120.0}, "initial": {"offset": OFFSET},
                                    "controller": {"attitude": form},
                                    "reference": {"type": "figure8", "timing": timing}})
            rel = np.degrees(np.abs(np.unwrap(c["psi"]) - np.unwrap(c["ref_psi"]))).max()
            row.append(f"{rel:.0f} deg, {_fmt(_under_from(c['t'], _errors(c), 0.5, 0.0))}")
        out.append("| " + " | ".join(row) + " |")

    out.append("\n**The 0.1 m/s current toward 135 deg**, seeds 1-3: total RMS [m]\n")
    out.append("| form | fixed | wait |\n|---|---|---|")
    for form in FORMS:
        row = [form]
        for timing in ("fixed", "wait"):
            tot = [_sim("figure8", {"run": {"seed": seed},
                                    "current": {"direction_deg": 135.0},
                                    "controller": {"attitude": form},
                                    "reference": {"type": "figure8", "timing": timing}}
                        )[0]["table1_rms_m"]["total"] for seed in (1, 2, 3)]
            row.append(" / ".join(f"{v:.3f}" for v in tot))
        out.append("| " + " | ".join(row) + " |")
    body = "\n".join(out)
    print(body)
    if not args.no_doc:
        write_section("guidance", "Guidance and DVL loss (hil sim)", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
