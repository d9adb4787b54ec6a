"""Monte-Carlo sweeps (``hil sweep``): a scenario over a grid of settings x N seeds.

Every run is an ordinary :func:`hil.sim.runner.run` of ``load_scenario(SCENARIO, overrides)``; its
overrides (the sweep's ``--set`` values, then the grid point's values, then ``run.seed``) are
stored in its row, so ``hil sim SCENARIO --set ...`` with them gives the same numbers, bit for
bit. On the ``driver`` command path the run seed is also the jitter schedule's seed
(``rig.jitter.seed``) unless the sweep sets that key itself: each seed then draws its own
delays and drops.

Runs go to a pool of worker processes on this machine (one per core by default), or, with a
scheduler address (``--scheduler``, ``[sweep] scheduler``), to a Dask distributed cluster
(:mod:`hil.sim.cluster`): the same :func:`run_task` either way, so the rows are the same. A run
that diverges is recorded with ``status = "diverged"``, one that raises with
``status = "error"`` and the exception in ``reason``; neither is dropped. Ctrl-C (or SIGTERM)
stops the runs (cancels the cluster's outstanding tasks) and the rows finished so far are
written as usual, with ``interrupted`` in ``sweep.json``.

Rows go to disk as they finish and are not kept in memory (:mod:`hil.sim.sweep_store`); a
sweep directory can be resumed (``resume=True``, ``hil sweep --resume DIR``): only the rows it
lacks are run, with the spec and code it was started with (:func:`resume_spec` checks both).

Files of a sweep directory:

- ``runs.csv`` / ``runs.parquet``: one row per run (:data:`RUN_COLUMNS` after the grid keys),
  sorted by index; ``runs.csv`` also grows row by row while the sweep runs, and ``parts/``
  holds the finished rows as Parquet until the end;
- ``points.csv`` / ``points.parquet``: per grid point, the run counts and mean, p5, p50, p95
  and max of each of :data:`STAT_METRICS` over the runs that completed without diverging;
- ``sweep.json``: the sweep's settings (what ``--resume`` reads), the code's fingerprint,
  counts, timing (written at the start with ``state = "running"``); ``scenario.toml``: the
  resolved scenario of the first run;
- ``rms_vs_<key>.png`` per grid key and ``rms_distribution.png``.

No numpy batching of vehicles: a batched integrator would not give the single runs' numbers
bit for bit (operation order, vectorised transcendental functions), and rows that match
``hil sim`` exactly are the contract.
"""
from __future__ import annotations

import csv
import itertools
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence, overload

import numpy as np

from drivers.driver import CHANNELS
from drivers.limits import Limit
from hil.options import parse_value
from hil.scenario.loader import ScenarioError, load_scenario, parse_overrides
from hil.sim.sweep_report import (
    STAT_COLUMNS,
    STAT_METRICS,
    STATISTICS,
    StatColumns,
    summarise,
    write_plots,
)
from hil.sim.sweep_store import RowStore, column_types, csv_value, read_rows

__all__ = ["GridAxis", "SweepSpec", "RunTask", "SweepResult", "parse_grid", "run_task",
           "point_summary", "execute", "write_plots", "spec_record", "resume_spec",
           "RUN_COLUMNS", "STAT_METRICS", "STATISTICS"]

_LIMIT_NAMES = tuple(f.name.lower() for f in Limit if f and f is not Limit.NONFINITE)
_SAT_CHANNELS = ("thruster", "stern", "rudder")
_CTRL_FLAGS = (("n", "lim_n"), ("s", "lim_s"), ("r", "lim_r"))

# one row per run, after its grid values; None where a value does not apply (a run that
# raised, or a driver counter on the direct path)
RUN_COLUMNS: tuple[str, ...] = (
    "index", "point", "seed", "status", "diverged", "reason", "command_path",
    "rms_along_m", "rms_lateral_m", "rms_vertical_m", "rms_total_m", "max_error_m",
    "chatter_rudder_deg", "chatter_stern_deg", "chatter_thruster_rpm",
    *(f"sat_{ch}_{k}" for ch in _SAT_CHANNELS for k in ("magnitude", "rate", "sign")),
    # control steps on which the controller's limiter f(n) flagged each limit
    *(f"lim_{ch}_{k}" for ch, _ in _CTRL_FLAGS for k in _LIMIT_NAMES),
    # driver path: the driver core's counters (limits per CAN channel, drops, watchdog)
    *(f"drv_limits_{ch}_{k}" for ch in CHANNELS for k in _LIMIT_NAMES),
    "drv_frames_dropped_jitter", "drv_rejected", "drv_watchdog_trips",
    "held_samples", "failsafe_samples", "dvl_dropouts", "dvl_glitches",
    "duration_s", "samples", "wall_s", "cpu_s", "overrides",
)
# rig keys that act in process (on the driver path); other rig.* keys are for the rig only
_DRIVER_KEYS = ("rig.jitter.", "rig.driver.", "rig.devices.")


# --------------------------------------------------------------------------- the spec


def _split_values(text: str) -> list[str]:
    """``"0.1,[1, 2],'a,b'"`` -> ``["0.1", "[1, 2]", "'a,b'"]``: commas outside brackets and
    quotes separate values."""
    out, cur, depth, quote = [], [], 0, ""
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = ""
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


@dataclass(frozen=True)
class GridAxis:
    """One grid key (dotted scenario key) and its values, with the TOML text of each."""

    key: str
    values: tuple[Any, ...]
    texts: tuple[str, ...]

    def __post_init__(self) -> None:
        parts = self.key.split(".")
        if len(parts) < 2 or not all(p.strip() for p in parts):
            raise ScenarioError(f"--grid key must be section.key, got {self.key!r}")
        if not self.values or len(self.values) != len(self.texts):
            raise ScenarioError(f"--grid {self.key}: needs at least one value")
        if any(t == "" for t in self.texts):
            raise ScenarioError(f"--grid {self.key}: empty value in {','.join(self.texts)!r}")
        if len(set(self.texts)) != len(self.texts):
            raise ScenarioError(f"--grid {self.key}: repeated value")

    @property
    def numeric(self) -> bool:
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values)


def parse_grid(items: Iterable[str]) -> tuple[GridAxis, ...]:
    """``["rig.jitter.high=0,0.1", "current.speed=0.1,0.2"]`` -> grid axes (values as TOML)."""
    axes: list[GridAxis] = []
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--grid expects key=v1,v2,..., got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        texts = tuple(_split_values(text))
        axes.append(GridAxis(key, tuple(parse_value(t) for t in texts), texts))
    keys = [a.key for a in axes]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ScenarioError(f"--grid key given twice: {', '.join(dup)}")
    return tuple(axes)


class RunTask(NamedTuple):
    """One run of a sweep: its index, grid point, the point's values, seed and overrides."""

    index: int
    point: int
    params: tuple[tuple[str, Any], ...]
    seed: int
    overrides: tuple[str, ...]  # --set items, in order (later ones win)


def _set_key(item: str) -> str:
    return item.split("=", 1)[0].strip()


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep: ``scenario`` (built-in name or TOML file), the base ``overrides``
    (``--set`` items), the ``grid`` (every combination of the axes' values) and the run
    ``seeds``; ``jobs`` worker processes (0 = one per core)."""

    scenario: str
    overrides: tuple[str, ...] = ()
    grid: tuple[GridAxis, ...] = ()
    seeds: tuple[int, ...] = (1,)
    jobs: int = 0

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ScenarioError("a sweep needs at least one seed (--seeds N >= 1)")
        for s in self.seeds:
            if isinstance(s, bool) or not isinstance(s, int) or s < 0:
                raise ScenarioError(f"seeds must be integers >= 0, got {s!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ScenarioError("seeds must not repeat")
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 0:
            raise ScenarioError(f"--jobs must be an integer >= 1 (0 = every core), got "
                                f"{self.jobs!r}")
        for item in self.overrides:
            if "=" not in item:
                raise ScenarioError(f"--set expects key=value, got {item!r}")
        keys = [_set_key(i) for i in self.overrides] + [a.key for a in self.grid]
        if "run.seed" in keys:
            raise ScenarioError("run.seed is set by the sweep: use --seeds N and --first-seed")
        for a in self.grid:
            if a.key.startswith("sweep."):
                raise ScenarioError(f"--grid {a.key}: sweep.* keys say how the sweep runs, "
                                    "not what a run does")
            if a.key.startswith("rig.") and not a.key.startswith(_DRIVER_KEYS):
                raise ScenarioError(
                    f"--grid {a.key}: has no effect in process (only rig.jitter.*, "
                    "rig.driver.* and rig.devices.* act, on run.command_path=driver)")

    @property
    def workers(self) -> int:
        return self.jobs or os.cpu_count() or 1

    def points(self) -> list[tuple[tuple[str, Any], ...]]:
        """Grid points in order (the last axis varies fastest); one empty point without grid."""
        combos = itertools.product(*(range(len(a.values)) for a in self.grid))
        return [tuple((a.key, a.values[i]) for a, i in zip(self.grid, idx)) for idx in combos]

    def _point_sets(self, idx: tuple[int, ...]) -> list[str]:
        return list(self.overrides) + [f"{a.key}={a.texts[i]}" for a, i in zip(self.grid, idx)]

    def prepare(self) -> "RunList":
        """Validate every grid point (loading its scenario once) and list the runs:
        points x seeds, point-major. Raises :class:`ScenarioError` naming the bad point, or
        when rig.jitter/driver/devices keys are given but no point is on the driver path."""
        pin_jitter_seed = "rig.jitter.seed" not in (
            [_set_key(i) for i in self.overrides] + [a.key for a in self.grid])
        plans: list[tuple[tuple[tuple[str, Any], ...], tuple[str, ...], bool]] = []
        any_driver = False
        combos = list(itertools.product(*(range(len(a.values)) for a in self.grid)))
        for p, idx in enumerate(combos):
            sets = self._point_sets(idx)
            params = tuple((a.key, a.values[i]) for a, i in zip(self.grid, idx))
            try:
                scn = load_scenario(self.scenario,
                                    parse_overrides(sets + [f"run.seed={self.seeds[0]}"]))
            except ScenarioError as e:
                where = ", ".join(f"{k}={v!r}" for k, v in params) or "the base scenario"
                raise ScenarioError(f"grid point {where}: {e}") from None
            driver = scn.command_path == "driver"
            any_driver = any_driver or driver
            plans.append((params, tuple(sets), driver and pin_jitter_seed))
        idle = [k for k in [_set_key(i) for i in self.overrides] + [a.key for a in self.grid]
                if k.startswith(_DRIVER_KEYS)]
        if idle and not any_driver:
            raise ScenarioError(
                f"{idle[0]} has no effect on run.command_path=direct: add --set "
                "run.command_path=driver to run the commands through the CAN driver core")
        return RunList(tuple(plans), self.seeds)


class RunList(Sequence[RunTask]):
    """The runs of a sweep, points x seeds (point-major), each made when asked for: memory
    by grid point, not by run (a sweep of 100,000 runs holds a few points' settings)."""

    def __init__(self, plans: tuple[tuple[tuple[tuple[str, Any], ...], tuple[str, ...], bool],
                                    ...], seeds: tuple[int, ...]) -> None:
        self._plans = plans  # per point: (params, --set items, seed the jitter too)
        self._seeds = seeds

    def __len__(self) -> int:
        return len(self._plans) * len(self._seeds)

    @overload
    def __getitem__(self, i: int) -> RunTask: ...

    @overload
    def __getitem__(self, i: slice) -> list[RunTask]: ...

    def __getitem__(self, i: int | slice) -> RunTask | list[RunTask]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"run {i} of a sweep of {n}")
        p, k = divmod(i, len(self._seeds))
        params, sets, jitter = self._plans[p]
        seed = self._seeds[k]
        extra = (f"run.seed={seed}",) + ((f"rig.jitter.seed={seed}",) if jitter else ())
        return RunTask(i, p, params, seed, sets + extra)


# --------------------------------------------------------------------------- one run


def _empty_row(task: RunTask) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(RUN_COLUMNS)
    row.update(index=task.index, point=task.point, seed=task.seed,
               overrides=json.dumps(list(task.overrides)))
    return row


def run_task(scenario: str | dict[str, Any], task: RunTask) -> dict[str, Any]:
    """Run one task; always returns its row (``status`` ok | diverged | error), never raises
    an ``Exception`` (KeyboardInterrupt passes)."""
    from hil.sim.runner import run

    t0, c0 = time.perf_counter(), time.process_time()
    row = _empty_row(task)
    try:
        res = run(_scenario_for(scenario, task))
        row.update(_metrics(res.summary, res.columns))
    except Exception as e:  # recorded, with its seed: a sweep never drops a run
        row.update(status="error", diverged=False, reason=f"{type(e).__name__}: {e}")
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    return row


_SEED_KEYS = ("run.seed", "rig.jitter.seed")
_cache: dict[str, Any] = {}  # one scenario, per worker process (its threads share it)
_cache_lock = threading.Lock()


def _scenario_for(scenario: str | dict[str, Any], task: RunTask) -> Any:
    """``load_scenario(scenario, task.overrides)``. Runs of one grid point differ only in the
    seed keys the sweep sets (:data:`_SEED_KEYS`), so the point's scenario is loaded once per
    worker (the path's arc-length tables take most of a load) and given each run's seed:
    ``Scenario.seed``, ``raw`` and, when the sweep set it, ``rig.jitter.seed``, in the
    scenario and in each scheduled one — the only places ``load_scenario`` puts them
    (tests/test_sweep.py checks rows against fresh loads)."""
    from dataclasses import replace

    seeds = {_set_key(i): i.split("=", 1)[1].strip() for i in task.overrides
             if _set_key(i) in _SEED_KEYS}
    rest = tuple(i for i in task.overrides if _set_key(i) not in _SEED_KEYS)
    key = json.dumps([scenario, rest, sorted(seeds)])
    with _cache_lock:
        base = _cache.get(key)
    if base is None:
        base = load_scenario(scenario, parse_overrides(list(task.overrides)))
        with _cache_lock:
            _cache.clear()
            _cache[key] = base
    seed = int(seeds["run.seed"])
    js = int(seeds["rig.jitter.seed"]) if "rig.jitter.seed" in seeds else None

    def reseed(sc: Any) -> Any:
        raw = {**sc.raw, "run": {**sc.raw["run"], "seed": seed}}
        rig = sc.rig
        if js is not None:
            raw["rig"] = {**raw["rig"], "jitter": {**raw["rig"]["jitter"], "seed": js}}
            rig = replace(rig, jitter={**rig.jitter, "seed": js})
        return replace(sc, seed=seed, raw=raw, rig=rig)

    return replace(reseed(base), schedule=tuple((t, reseed(sc)) for t, sc in base.schedule))


def _metrics(s: Mapping[str, Any], cols: Mapping[str, np.ndarray]) -> dict[str, Any]:
    m = s["table1_rms_m"]
    ch = s["chatter_rms_step"]
    out: dict[str, Any] = {
        "status": "diverged" if s["diverged"] else "ok",
        "diverged": bool(s["diverged"]),
        "reason": s["diverged_reason"],
        "command_path": s.get("command_path", "direct"),
        "rms_along_m": m["along_track"], "rms_lateral_m": m["lateral"],
        "rms_vertical_m": m["vertical"], "rms_total_m": m["total"],
        "max_error_m": s["max_error_m"],
        "chatter_rudder_deg": ch["rudder_deg"], "chatter_stern_deg": ch["stern_deg"],
        "chatter_thruster_rpm": ch["thruster_rpm"],
        "held_samples": s["held_samples"], "failsafe_samples": s["failsafe_samples"],
        "dvl_dropouts": s["sensor_events"].get("dvl_dropouts", 0),
        "dvl_glitches": s["sensor_events"].get("dvl_glitches", 0),
        "duration_s": s["duration_s"], "samples": s["samples"],
    }
    for c in _SAT_CHANNELS:
        for k in ("magnitude", "rate", "sign"):
            out[f"sat_{c}_{k}"] = s["saturation_share"][c][k]
    for c, col in _CTRL_FLAGS:
        flags = cols[col].astype(np.int64)
        for k in _LIMIT_NAMES:
            out[f"lim_{c}_{k}"] = int(np.count_nonzero(flags & int(Limit[k.upper()])))
    drv = s.get("driver")
    if drv is not None:
        c = drv["counters"]
        for chn in CHANNELS:
            for k in _LIMIT_NAMES:
                out[f"drv_limits_{chn}_{k}"] = c[f"limits.{chn}.{k}"]
        out["drv_frames_dropped_jitter"] = c["frames.dropped_jitter"]
        out["drv_rejected"] = sum(v for key, v in c.items() if key.startswith("rejected."))
        out["drv_watchdog_trips"] = c["watchdog.trips"]
    return out


# --------------------------------------------------------------------------- summaries


def point_summary(rows: Sequence[Mapping[str, Any]], grid: Sequence[GridAxis],
                  n_points: int | None = None) -> list[dict[str, Any]]:
    """Per grid point of ``rows``: its values, run counts by status, and :data:`STATISTICS`
    of each of :data:`STAT_METRICS` over its ``ok`` runs (diverged and failed runs only
    counted); every point ``0 .. n_points-1`` when given, else the points of the rows."""
    first: dict[int, Mapping[str, Any]] = {}
    for r in rows:
        first.setdefault(int(r["point"]), r)
    ids = range(n_points) if n_points is not None else sorted(first)
    points = [tuple((a.key, first[p][a.key]) for a in grid) if p in first else None
              for p in range(max(ids, default=-1) + 1)]
    out = summarise(StatColumns.of_rows(rows), grid, points)
    return [out[p] for p in ids]


# --------------------------------------------------------------------------- files


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow(csv_value(r[c]) for c in columns)


def _write_parquet(path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {}
    for c in columns:
        vals = [r[c] for r in rows]
        if all(v is None or isinstance(v, (list, tuple)) for v in vals):
            vals = [None if v is None else json.dumps(v) for v in vals]
        data[c] = pa.array(vals)
    pq.write_table(pa.table(data), path, compression="zstd")


# --------------------------------------------------------------------------- progress


class Progress:
    """A one-line progress bar with ETA on ``stream`` (redrawn on a terminal, a line per 10 %
    otherwise); the ETA is the rate of the rows finished so far (futures completed, on a
    cluster) over the rows left."""

    def __init__(self, total: int, stream: Any = None, width: int = 28, start: int = 0) -> None:
        self.total = total
        self.start = start  # done before this sweep began (a resumed sweep): not in the ETA
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self.t0 = time.monotonic()
        self._last_draw = -math.inf
        self._last_decile = -1

    def line(self, done: int, bad: int) -> str:
        el = time.monotonic() - self.t0
        frac = done / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        new = done - self.start
        eta = el / new * (self.total - done) if new > 0 else math.nan
        eta_s = "--" if not math.isfinite(eta) else f"{eta:.0f} s"
        extra = f", {bad} diverged/failed" if bad else ""
        return (f"[{'#' * fill}{'.' * (self.width - fill)}] {done}/{self.total} "
                f"{frac:4.0%}  {el:.0f} s elapsed, eta {eta_s}{extra}")

    def update(self, done: int, bad: int, final: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            if final or now - self._last_draw >= 0.1:
                self._last_draw = now
                end = "\n" if final else ""
                print("\r" + self.line(done, bad), end=end, file=self.stream, flush=True)
        else:
            dec = int(10 * done / self.total) if self.total else 10
            if dec > self._last_decile or (final and dec < 10):
                self._last_decile = dec
                print(self.line(done, bad), file=self.stream, flush=True)


# --------------------------------------------------------------------------- running


@dataclass
class SweepResult:
    run_dir: Path
    points: list[dict[str, Any]]
    interrupted: bool
    wall_s: float
    info: dict[str, Any]
    plots: list[Path]
    grid: tuple[GridAxis, ...] = ()

    @property
    def rows(self) -> list[dict[str, Any]]:
        """Every row, read from ``runs.parquet`` (by index; list-valued grid keys decoded)."""
        types = column_types((), {a.key: a.values for a in self.grid})
        return read_rows(self.run_dir, [k for k, t in types.items() if t == "json"])


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _warm_up(tasks: Sequence[RunTask], scenario: str) -> None:
    """Imports and caches the workers would otherwise each pay for (they fork from here)."""
    import scipy.optimize  # noqa: F401  (initial_state's trim solve)

    from drivers.codec import load_database
    from hil.sim import runner as sim  # noqa: F401

    load_database()
    if tasks:
        load_scenario(scenario, parse_overrides(list(tasks[0].overrides)))


def _pool_context() -> Any:
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    return mp.get_context("fork" if "fork" in methods else methods[0])


def _scenario_digest(scenario: str) -> str:
    import hashlib

    from hil.scenario.files import read_scenario

    data, _ = read_scenario(scenario)
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def spec_record(spec: SweepSpec) -> dict[str, Any]:
    """What ``sweep.json`` keeps of the spec, for ``--resume``: the scenario (a file as its
    absolute path, with a digest of its contents), the --set items, the grid as given, the
    seeds."""
    scenario = spec.scenario
    if Path(scenario).is_file():
        scenario = str(Path(scenario).resolve())
    return {"scenario": scenario, "scenario_sha256": _scenario_digest(spec.scenario),
            "set": list(spec.overrides),
            "grid_args": [f"{a.key}={','.join(a.texts)}" for a in spec.grid],
            "seeds": list(spec.seeds)}


def resume_spec(run_dir: str | Path, jobs: int = 0) -> SweepSpec:
    """The spec of the sweep in ``run_dir`` (its ``sweep.json``), checked: the scenario file
    is unchanged and this machine runs the code the sweep started with (else
    :class:`ScenarioError` saying what differs)."""
    from hil.sim.cluster import fingerprint

    path = Path(run_dir) / "sweep.json"
    try:
        info = json.loads(path.read_text())
        rec = {k: info[k] for k in ("scenario", "scenario_sha256", "set", "grid_args",
                                    "seeds")}
    except FileNotFoundError:
        raise ScenarioError(f"--resume {run_dir}: no sweep.json there (not a sweep "
                            "directory)") from None
    except (ValueError, KeyError) as e:
        raise ScenarioError(f"--resume {run_dir}: sweep.json is not a sweep's ({e})") from None
    spec = SweepSpec(rec["scenario"], overrides=tuple(rec["set"]),
                     grid=parse_grid(rec["grid_args"]), seeds=tuple(rec["seeds"]), jobs=jobs)
    if _scenario_digest(spec.scenario) != rec["scenario_sha256"]:
        raise ScenarioError(f"--resume {run_dir}: the scenario {spec.scenario} changed since "
                            "the sweep started (its rows would mix two scenarios)")
    then, now = info.get("fingerprint") or {}, fingerprint()
    diff = sorted(k for k in now if k != "commit" and then.get(k) != now[k])
    if diff:
        what = ", ".join(f"{k} {then.get(k)!r} -> {now[k]!r}" for k in diff)
        raise ScenarioError(f"--resume {run_dir}: the sweep's rows were made by other code "
                            f"({what}); resume with that code or start a new sweep")
    return spec


def _write_info(run_dir: Path, info: Mapping[str, Any]) -> None:
    from hil.transport.messages import json_safe

    tmp = run_dir / "sweep.json.tmp"
    tmp.write_text(json.dumps(json_safe(dict(info)), indent=2) + "\n")
    os.replace(tmp, run_dir / "sweep.json")


def execute(spec: SweepSpec, run_dir: str | Path, progress: bool = True,
            stream: Any = None, plots: bool = True,
            on_row: Callable[[dict[str, Any]], None] | None = None, *,
            scheduler: str = "", resume: bool = False) -> SweepResult:
    """Run every task of ``spec`` into ``run_dir`` (created) on this machine's pool, or on
    the Dask cluster of ``scheduler``; ``resume`` runs only the rows ``run_dir`` lacks (see
    the module docstring). Raises :class:`hil.sim.cluster.ClusterError` when the cluster
    cannot run the sweep (before any run, or when a worker with other code joins: then the
    finished rows are kept, and ``resume`` goes on)."""
    from hil.results.rundir import write_scenario
    from hil.sim import cluster

    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    tasks = spec.prepare()
    record = spec_record(spec)
    if resume and not (run_dir / "sweep.json").exists():
        raise ScenarioError(f"--resume {run_dir}: no sweep.json there (not a sweep directory)")
    client = cluster.connect(scheduler) if scheduler else None
    try:
        threads, names = cluster.cluster_threads(client) if client else (0, [])
        run_dir.mkdir(parents=True, exist_ok=True)
        first = load_scenario(spec.scenario, parse_overrides(list(tasks[0].overrides)))
        write_scenario(run_dir, first.raw)
        grid_keys = [a.key for a in spec.grid]
        columns = grid_keys + [c for c in RUN_COLUMNS if c not in grid_keys]
        types = column_types(RUN_COLUMNS, {a.key: a.values for a in spec.grid})
        store = RowStore(run_dir, columns, types, len(tasks), resume=resume)
        base_info = {**record, "fingerprint": cluster.fingerprint(),
                     "scheduler": scheduler or None, "workers": names or None,
                     "jobs": threads if client else min(spec.workers, len(tasks)),
                     "runs_planned": len(tasks)}
        _write_info(run_dir, {**base_info, "state": "running", "runs_done": store.count})
        return _run(spec, run_dir, tasks, store, client, base_info, t_start, progress, stream,
                    plots, on_row)
    finally:
        if client is not None:
            client.close()


def _run(spec: SweepSpec, run_dir: Path, tasks: "RunList", store: RowStore, client: Any,
         base_info: dict[str, Any], t_start: float, progress: bool, stream: Any, plots: bool,
         on_row: Callable[[dict[str, Any]], None] | None) -> SweepResult:
    from hil.sim import cluster

    todo = (t for t in tasks if not store.has(t.index))
    workers = base_info["jobs"]
    shipped = _shipped(spec.scenario) if client is not None else spec.scenario
    spent = {"duration_s": 0.0, "wall_s": 0.0, "cpu_s": 0.0}  # of this session's rows
    if client is None and store.count < len(tasks):
        _warm_up(tasks, spec.scenario)
    bar = Progress(len(tasks), stream, start=store.count) if progress else None
    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    in_main = _in_main_thread()
    if in_main:
        signal.signal(signal.SIGTERM, on_term)
    t0 = time.perf_counter()

    def take(row: dict[str, Any]) -> None:
        task = tasks[row["index"]]
        row.update(dict(task.params))
        if store.add(row):
            for k in spent:
                spent[k] += row[k] or 0.0
            if on_row is not None:
                on_row(row)
        if bar:
            bar.update(store.count, store.bad)

    interrupted = False
    refused: str | None = None
    pool = None
    try:
        if client is not None:
            cluster.run_tasks(client, run_task, todo,
                              args_of=lambda t: (shipped, t), take=take,
                              error_row=_error_row)
        elif workers <= 1:
            for task in todo:
                take(run_task(spec.scenario, task))
        elif store.count < len(tasks):
            from functools import partial

            pool = _pool_context().Pool(workers, initializer=_ignore_sigint)
            for row in pool.imap_unordered(partial(run_task, spec.scenario), todo, chunksize=1):
                take(row)
            pool.close()
            pool.join()
            pool = None
    except KeyboardInterrupt:
        interrupted = True
    except cluster.VersionMismatch as e:
        refused = str(e)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        if in_main:
            signal.signal(signal.SIGTERM, old_term)
        store.close()
    t1 = time.perf_counter()
    wall = t1 - t0
    if bar:
        bar.update(store.count, store.bad, final=True)
    stats = StatColumns()
    store.finish(stats.add, STAT_COLUMNS)
    cols = stats.get()
    point_values = spec.points()
    points = summarise(cols, spec.grid, point_values)
    done_points = [p for p in points if p["runs"]]
    grid_keys = [a.key for a in spec.grid]
    pcols = ["point", *grid_keys, "runs", "ok", "diverged", "error",
             *(f"{m}_{k}" for m in STAT_METRICS for k in STATISTICS)]
    _write_csv(run_dir / "points.csv", done_points, pcols)
    _write_parquet(run_dir / "points.parquet", done_points, pcols)
    t2 = time.perf_counter()
    written = write_plots(run_dir, cols, spec.grid) if (plots and store.count) else []
    t3 = time.perf_counter()
    status = cols["status"]
    ok = int(np.count_nonzero(status == "ok"))
    info = {
        **base_info,
        "state": "refused" if refused else "interrupted" if interrupted else "done",
        "grid": {a.key: list(a.values) for a in spec.grid},
        "runs_done": store.count, "runs_resumed": store.resumed,
        "duplicates_dropped": store.duplicates, "ok": ok,
        "diverged": int(np.count_nonzero(status == "diverged")),
        "error": int(np.count_nonzero(status == "error")),
        "interrupted": interrupted, "refused": refused,
        # wall_time_s: the runs (pool start to the last row); the phases around them apart
        "timing": {"wall_time_s": wall, "prepare_s": t0 - t_start, "write_s": t2 - t1,
                   "plots_s": t3 - t2, "simulated_s": spent["duration_s"],
                   "aggregate_real_time_factor": spent["duration_s"] / wall if wall > 0
                   else None,
                   "wall_s_in_runs": spent["wall_s"], "cpu_s_in_runs": spent["cpu_s"]},
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    _write_info(run_dir, info)
    if refused:
        raise cluster.ClusterError(f"{refused}; {store.count} of {len(tasks)} rows kept in "
                                   f"{run_dir} (hil sweep --resume {run_dir} goes on)")
    return SweepResult(run_dir, points, interrupted, wall, info, written, spec.grid)


def _shipped(scenario: str) -> str | dict[str, Any]:
    """The scenario as the workers get it: a built-in by name (the workers' code is this
    code), a file as its contents (the workers need not see this machine's files)."""
    if Path(scenario).is_file():
        from hil.scenario.files import read_scenario

        return read_scenario(scenario)[0]
    return scenario


def _error_row(task: RunTask, exc: BaseException) -> dict[str, Any]:
    row = _empty_row(task)
    row.update(status="error", diverged=False, reason=f"{type(exc).__name__}: {exc}")
    return row


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
