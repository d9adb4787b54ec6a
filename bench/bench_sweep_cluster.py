"""Benchmark of sweeps on a Dask cluster (issue 18): `python bench/bench_sweep_cluster.py`
(`--quick`: 32 runs of 20 s, a 256-run memory sweep, nothing written: checks the script).

1. The same sweep — 256 seeds of the default scenario `figure8` (one 187.7 s lap each) —
   through a local Dask cluster of 2 workers (a `dask scheduler` and two `dask worker`
   processes of one thread each, started here on 127.0.0.1) and through the local pool
   (`--jobs 2`), alternating, ``--repeats`` times each; timed end to end around
   `hil.sim.sweep.execute` (connecting, every run, the files, no plots). Target: the cluster's
   best <= 1.15 x the pool's best. The rows of the two are compared with `==` (all but the
   wall and CPU times).
2. The client's memory over a 4,096-run sweep through the cluster: this process's RSS every
   128 rows, its peak (VmHWM) at the end. Flat = the RSS at the last row within a few MiB of
   the RSS after the first 1,024 rows (the anchor: imports, the Dask client's buffers and
   the allocator's arenas have settled by then; before it the RSS climbs by a few MiB).

Run it alone on a quiet machine (the load average is printed before and after).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import load_average as _load  # noqa: E402
from _report import write_section  # noqa: E402

from hil.sim.sweep import SweepSpec, execute  # noqa: E402
from hil.testing import DaskCluster  # noqa: E402

MACHINE = ("wall_s", "cpu_s")


def _status(field: str) -> float:
    """A VmRSS/VmHWM line of /proc/self/status, in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _timed(spec: SweepSpec, scheduler: str) -> tuple[float, list[dict], dict]:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = execute(spec, Path(d) / "sweep", progress=False, plots=False,
                      scheduler=scheduler)
        wall = time.perf_counter() - t0
        return wall, res.rows, res.info


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--memory-runs", type=int, default=4096)
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--quick", action="store_true", help="short runs, few of them, no write")
    args = ap.parse_args()
    short: tuple[str, ...] = ()
    if args.quick:
        args.runs, args.repeats, args.memory_runs, args.no_write = 32, 1, 256, True
        short = ("run.duration=20",)
    loads = [f"before: {_load()}"]
    spec = SweepSpec("figure8", overrides=short, seeds=tuple(range(1, args.runs + 1)), jobs=2)
    with tempfile.TemporaryDirectory() as logs:
        dask = DaskCluster(Path(logs))
        try:
            dask.add_worker("w1")
            dask.add_worker("w2")
            pool_walls, dask_walls = [], []
            pool_rows: list[dict] = []
            dask_rows: list[dict] = []
            for _ in range(args.repeats):
                w, pool_rows, pool_info = _timed(spec, "")
                pool_walls.append(w)
                w, dask_rows, dask_info = _timed(spec, dask.address)
                dask_walls.append(w)
                print(f"pool {pool_walls[-1]:.2f} s, cluster {dask_walls[-1]:.2f} s", flush=True)
            loads.append(f"after the timed sweeps: {_load()}")
            same = sum({k: v for k, v in a.items() if k not in MACHINE}
                       == {k: v for k, v in b.items() if k not in MACHINE}
                       for a, b in zip(pool_rows, dask_rows))

            # 2. memory of the client over a long sweep
            mem = SweepSpec("figure8", overrides=short,
                            seeds=tuple(range(1, args.memory_runs + 1)), jobs=2)
            samples: list[tuple[int, float]] = []

            def on_row(row: dict) -> None:
                n = len(samples_rows) + 1
                samples_rows.append(1)
                if n % 128 == 0 or n == args.memory_runs:
                    samples.append((n, _status("VmRSS")))

            samples_rows: list[int] = []
            rss_start = _status("VmRSS")
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                res = execute(mem, Path(d) / "sweep", progress=False, plots=True,
                              scheduler=dask.address, on_row=on_row)
                mem_wall = time.perf_counter() - t0
                mem_info = res.info
                rss_end = _status("VmRSS")
                hwm = _status("VmHWM")
            loads.append(f"after the memory sweep: {_load()}")
        finally:
            dask.close()

    best_pool, best_dask = min(pool_walls), min(dask_walls)
    ratio = best_dask / best_pool
    anchor_n = 1024 if args.memory_runs > 2048 else 128
    anchor = next((r for n, r in samples if n >= anchor_n), samples[0][1])
    trace = ", ".join(f"{n}: {r:.1f}" for n, r in samples if n % 512 == 0 or n == samples[-1][0])
    last = samples[-1][1]
    during = max(r for _, r in samples)
    lap = pool_info["timing"]["simulated_s"] / pool_info["runs_done"]
    body = f"""
`python bench/bench_sweep_cluster.py`: {args.runs} seeds of `figure8` ({lap:.1f} s laps, direct
path) through a local Dask cluster of 2 workers (`dask scheduler` + 2 x `dask worker
--nthreads 1 --no-nanny`, started by the script on 127.0.0.1) and through the local pool
(`--jobs 2`), alternating, {args.repeats} times each, timed around `hil.sim.sweep.execute`
(connect, runs, files; no plots). Both on the same 2 cores: on the cluster the scheduler and the
client share them with the workers. Load average (1/5/15 min) {'; '.join(loads)}.

| quantity | value | target |
|---|---|---|
| {args.runs} runs, local pool, 2 workers: best / median | {best_pool:.2f} / {statistics.median(pool_walls):.2f} s (all: {', '.join(f'{w:.2f}' for w in pool_walls)}) | anchor |
| {args.runs} runs, Dask cluster, 2 workers: best / median | {best_dask:.2f} / {statistics.median(dask_walls):.2f} s (all: {', '.join(f'{w:.2f}' for w in dask_walls)}) | |
| cluster / pool, best against best | **{ratio:.3f}x** | <= 1.15x ({'met' if ratio <= 1.15 else 'not met'}) |
| rows equal (all columns but wall and CPU time, `==`) | {same}/{len(pool_rows)} | all |
| {args.memory_runs}-run sweep on the cluster (plots included) | {mem_wall:.1f} s, {mem_info['ok']} ok, {mem_info['error']} error | |
| client RSS: at the start / after {anchor_n} rows (anchor) / at most while rows came in / at the last row / after the files | {rss_start:.1f} / {anchor:.1f} / {during:.1f} / {last:.1f} / {rss_end:.1f} MiB | flat |
| client RSS growth from the anchor to the last row | **{last - anchor:+.1f} MiB** ({(last - anchor) / anchor * 100:+.2f} %) over {args.memory_runs - anchor_n} rows | |
| client RSS by rows done (MiB) | {trace} | |
| client peak RSS (VmHWM, the whole script) | {hwm:.1f} MiB | report |
"""
    print(body)
    if not args.no_write:
        write_section("sweep-cluster", "Sweeps on a Dask cluster (hil sweep --scheduler)", body)


if __name__ == "__main__":
    main()
