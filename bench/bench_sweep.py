"""Benchmark of Monte-Carlo sweeps (issue 6): `python bench/bench_sweep.py`
(`--quick`: 20 s runs, 16 of them, nothing written: checks the script itself).

1. The target: a 256-run sweep (256 seeds) of the default scenario `figure8` (one 187.7 s lap
   each, direct command path) on every core, timed end to end by `hil.sim.sweep.execute` (pool
   start, the runs, writing runs/points CSV + Parquet and the plots), best and median of
   ``--repeats`` sweeps. Target: <= 15 s wall on 2 cores (about 3,200x real time in aggregate).
2. The same 16 seeds with `--jobs 1`, for the per-run cost and the parallel speed-up.
3. The jitter sweep of the acceptance: 3 settings of a uniform delay of every CAN frame on
   [0, high] (high = 0, 0.1, 0.3 s) x 16 seeds on the driver command path, full laps: its
   wall time, the Table-1 summary it gives, and every row checked against a single run.

Prints the load average before and after each part: run it on a quiet machine (load < 1).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import load_average as _load  # noqa: E402
from _report import write_section  # noqa: E402

from hil.sim.sweep import SweepSpec, execute, parse_grid  # noqa: E402


class _Done:
    """What the benchmark keeps of a sweep whose directory is gone: its info and rows."""

    def __init__(self, res: object) -> None:
        self.info = res.info  # type: ignore[attr-defined]
        self.points = res.points  # type: ignore[attr-defined]
        self.rows = res.rows  # type: ignore[attr-defined]


def _sweep(spec: SweepSpec) -> tuple[float, _Done]:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = execute(spec, Path(d) / "sweep", progress=False, plots=True)
        return time.perf_counter() - t0, _Done(res)


def _single(sets: list[str]) -> dict:
    from hil.scenario.loader import load_scenario, parse_overrides
    from hil.sim.runner import run

    return run(load_scenario("figure8", parse_overrides(sets))).summary


def _check_rows(rows: list, jobs: int) -> int:
    """How many rows equal a fresh single run of their overrides, in every Table-1 number,
    max error, chatter and dropped-frame count."""
    import json
    import multiprocessing as mp

    with mp.get_context("fork").Pool(jobs) as pool:
        singles = pool.map(_single, [json.loads(r["overrides"]) for r in rows])
    same = 0
    for r, s in zip(rows, singles):
        m = s["table1_rms_m"]
        same += (r["rms_along_m"], r["rms_lateral_m"], r["rms_vertical_m"], r["rms_total_m"],
                 r["max_error_m"], r["chatter_rudder_deg"],
                 r["drv_frames_dropped_jitter"]) == (
            m["along_track"], m["lateral"], m["vertical"], m["total"], s["max_error_m"],
            s["chatter_rms_step"]["rudder_deg"], s["driver"]["counters"]["frames.dropped_jitter"])
    return same


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--quick", action="store_true", help="20 s runs, 16 of them, no write")
    args = ap.parse_args()
    jobs = args.jobs or os.cpu_count() or 1
    short: tuple[str, ...] = ()
    if args.quick:
        args.runs, args.repeats, args.no_write = 16, 1, True
        short = ("run.duration=20",)

    loads = [f"before: {_load()}"]
    big = SweepSpec("figure8", overrides=short, seeds=tuple(range(1, args.runs + 1)), jobs=jobs)
    walls, phases, timings = [], [], []
    res = None
    for _ in range(args.repeats):
        w, res = _sweep(big)
        walls.append(w)
        phases.append(res.info["timing"]["wall_time_s"])
        timings.append(res.info["timing"])
        print(f"{args.runs} runs on {jobs} workers: {w:.2f} s (runs {phases[-1]:.2f} s), "
              f"load {_load()}", flush=True)
    loads.append(f"after the {args.runs}-run sweeps: {_load()}")
    info = res.info
    sim_s = info["timing"]["simulated_s"]
    per_run_cpu = info["timing"]["cpu_s_in_runs"] / info["runs_done"]
    per_run_wall = info["timing"]["wall_s_in_runs"] / info["runs_done"]
    best, med = min(walls), statistics.median(walls)
    bi = timings[walls.index(best)]
    totals = [r["rms_total_m"] for r in res.rows]

    serial = SweepSpec("figure8", overrides=short, seeds=tuple(range(1, 17)), jobs=1)
    w1, r1 = _sweep(serial)
    runs_serial = r1.info["timing"]["wall_time_s"]
    per_run_serial = runs_serial / 16
    loads.append(f"after the serial sweep: {_load()}")
    print(f"16 runs on 1 worker: {w1:.2f} s ({per_run_serial * 1e3:.0f} ms per run)", flush=True)

    jit = SweepSpec("figure8", overrides=short + ("run.command_path=driver",
                                                  "rig.jitter.distribution=uniform"),
                    grid=parse_grid(["rig.jitter.high=0.0,0.1,0.3"]),
                    seeds=tuple(range(1, 17)), jobs=jobs)
    wj, rj = _sweep(jit)
    loads.append(f"after the jitter sweep: {_load()}")
    print(f"jitter sweep 48 runs: {wj:.2f} s", flush=True)
    jrows = []
    for p in rj.points:
        jrows.append(
            f"| {p['rig.jitter.high']:g} | {p['ok']}/{p['runs']} | {p['rms_total_m_mean']:.4f} | "
            f"{p['rms_total_m_p5']:.4f} | {p['rms_total_m_p50']:.4f} | {p['rms_total_m_p95']:.4f} "
            f"| {p['rms_total_m_max']:.4f} | {p['rms_lateral_m_mean']:.4f} |")
    drops = [r["drv_frames_dropped_jitter"] for r in rj.rows]
    same = _check_rows(rj.rows, jobs)
    print(f"rows equal to single runs: {same}/{len(rj.rows)}", flush=True)
    per_run_drv = rj.info["timing"]["cpu_s_in_runs"] / rj.info["runs_done"]

    body = f"""
`python bench/bench_sweep.py` ({args.repeats} sweeps of {args.runs} runs, then 16 runs serially,
then the jitter sweep). Each sweep is timed end to end around `hil.sim.sweep.execute`: pool start,
every run (`load_scenario` + `hil.sim.runner.run`), and writing `runs.csv`/`.parquet`,
`points.csv`/`.parquet`, `sweep.json` and the plots. Load average (1/5/15 min)
{'; '.join(loads)}.

| quantity | value | target |
|---|---|---|
| {args.runs}-run sweep of `figure8` ({args.runs} seeds, {sim_s / info['runs_done']:.1f} s laps, direct path), {jobs} workers, best of {args.repeats} | **{best:.2f} s** wall ({sim_s / best:,.0f}x real time in aggregate) | <= 15 s ({'met' if best <= 15.0 else 'not met at this load'}) |
| the same, median of {args.repeats} | {med:.2f} s (all: {', '.join(f'{w:.2f}' for w in walls)}) | |
| phases of the best sweep: prepare (validate, imports) / runs (pool start to last row) / files / plots | {bi['prepare_s']:.2f} / {bi['wall_time_s']:.2f} / {bi['write_s']:.2f} / {bi['plots_s']:.2f} s | |
| per run inside the workers (last sweep): CPU time / wall time | {per_run_cpu * 1e3:.0f} ms / {per_run_wall * 1e3:.0f} ms | |
| runs x CPU per run / {jobs} workers (what the runs need of {jobs} idle cores) | {args.runs * per_run_cpu / jobs:.2f} s | |
| 16 runs on 1 worker, runs phase | {runs_serial:.2f} s ({per_run_serial * 1e3:.0f} ms per run); runs phase of the best sweep against {args.runs} x that: {per_run_serial * args.runs / bi['wall_time_s']:.2f}x on {jobs} workers | |
| total RMS over the {args.runs} seeds: mean / p5 / p95 / max | {statistics.mean(totals):.4f} / {sorted(totals)[int(0.05 * len(totals))]:.4f} / {sorted(totals)[int(0.95 * len(totals)) - 1]:.4f} / {max(totals):.4f} m | |

Jitter sweep on the driver command path (`--set run.command_path=driver --set
rig.jitter.distribution=uniform --grid rig.jitter.high=0.0,0.1,0.3 --seeds 16`, full laps):
{wj:.2f} s wall for 48 runs on {jobs} workers ({per_run_drv * 1e3:.0f} ms of CPU per run: the driver
core, the devices and a plant step split at every frame release); frames dropped by the
schedule (stale: overtaken by a newer frame of the same id) per run: {min(drops)} to {max(drops)}.
Each of the {len(rj.rows)} rows rerun alone (`hil.sim.runner.run` of `load_scenario("figure8", its
overrides)`): **{same}/{len(rj.rows)} identical** in the four RMS errors, max error, rudder chatter and
dropped frames (compared with `==`).

| jitter high [s] | ok/runs | total mean [m] | p5 | p50 | p95 | max | lateral mean [m] |
|---|---|---|---|---|---|---|---|
{chr(10).join(jrows)}
"""
    print(body)
    if not args.no_write:
        write_section("sweep", "Monte-Carlo sweeps (hil sweep)", body)


if __name__ == "__main__":
    main()
