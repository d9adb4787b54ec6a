"""hil sweep: Monte-Carlo sweeps of a scenario over a grid x seeds (issue 6)."""

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.cli import main
from hil.scenario.loader import ScenarioError, load_scenario, parse_overrides
from hil.sim.runner import run
from hil.sim.sweep import (
    RUN_COLUMNS,
    STAT_METRICS,
    SweepSpec,
    execute,
    parse_grid,
    point_summary,
    run_task,
)
from hil.testing import wait_for

ROOT = Path(__file__).resolve().parent.parent
JITTER_HIGH = (0.0, 0.1, 0.3)  # s: uniform delay on [0, high] of every CAN frame
SEEDS = 16
# what a row must reproduce exactly (not the wall time)
EXACT = [c for c in RUN_COLUMNS if c not in ("wall_s", "cpu_s", "index", "point")]


@pytest.fixture(scope="module")
def jitter_sweep(tmp_path_factory):
    """The acceptance sweep, through the command line: the default scenario (20 s of it)
    on the driver path, 3 jitter settings x 16 seeds, on 2 workers."""
    out = tmp_path_factory.mktemp("sweep") / "jitter"
    rc = main(["sweep", "figure8", "--seeds", str(SEEDS), "--jobs", "2", "--quiet",
               "--grid", "rig.jitter.high=" + ",".join(str(v) for v in JITTER_HIGH),
               "--set", "rig.jitter.distribution=uniform", "--set", "run.command_path=driver",
               "--set", "run.duration=20", "--out", str(out)])
    assert rc == 0
    return out


def _rows(out):
    return pq.read_table(out / "runs.parquet").to_pylist()


@pytest.mark.slow  # a sweep
def test_rows_match_single_hil_sim_runs_exactly(jitter_sweep):
    rows = _rows(jitter_sweep)
    assert len(rows) == len(JITTER_HIGH) * SEEDS
    assert [r["index"] for r in rows] == list(range(len(rows)))
    seen = set()
    for r in rows:
        sets = json.loads(r["overrides"])
        assert f"run.seed={r['seed']}" in sets and f"rig.jitter.seed={r['seed']}" in sets
        assert f"rig.jitter.high={r['rig.jitter.high']}" in sets
        seen.add((r["rig.jitter.high"], r["seed"]))
        single = run(load_scenario("figure8", parse_overrides(sets)))
        again = run_task("figure8", _task_of(r))
        for c in EXACT:
            assert again[c] == r[c], c
        s = single.summary
        assert r["status"] == "ok" and r["command_path"] == "driver"
        assert r["rms_total_m"] == s["table1_rms_m"]["total"]
        assert r["rms_along_m"] == s["table1_rms_m"]["along_track"]
        assert r["rms_lateral_m"] == s["table1_rms_m"]["lateral"]
        assert r["rms_vertical_m"] == s["table1_rms_m"]["vertical"]
        assert r["chatter_rudder_deg"] == s["chatter_rms_step"]["rudder_deg"]
        assert r["sat_thruster_magnitude"] == s["saturation_share"]["thruster"]["magnitude"]
        assert r["drv_frames_dropped_jitter"] == s["driver"]["counters"]["frames.dropped_jitter"]
    assert len(seen) == len(rows)


def _task_of(row):
    from hil.sim.sweep import RunTask

    return RunTask(row["index"], row["point"], (), row["seed"],
                   tuple(json.loads(row["overrides"])))


@pytest.mark.slow  # a sweep
def test_direct_path_rows_match_fresh_loads(tmp_path):
    """Workers load a grid point's scenario once and give each run its seed; on the direct
    path too the rows are those of fresh single runs, and the seeds differ."""
    spec = SweepSpec("figure8", overrides=("run.duration=8",),
                     grid=parse_grid(["current.speed=0.1,0.3"]), seeds=(1, 2, 5), jobs=1)
    rows = execute(spec, tmp_path, progress=False, plots=False).rows
    assert len(rows) == 6 and len({r["rms_total_m"] for r in rows}) == 6
    for r in rows:
        sets = json.loads(r["overrides"])
        assert not any(s.startswith("rig.") for s in sets)
        s = run(load_scenario("figure8", parse_overrides(sets))).summary
        assert r["rms_total_m"] == s["table1_rms_m"]["total"] and r["seed"] == s["seed"]
        assert r["max_error_m"] == s["max_error_m"]


@pytest.mark.slow  # a sweep
def test_a_row_is_what_hil_sim_prints(jitter_sweep, tmp_path, capsys):
    row = _rows(jitter_sweep)[-1]  # the largest jitter, the last seed
    args = ["sim", "figure8", "--no-plots", "--json", "--out", str(tmp_path / "one")]
    for s in json.loads(row["overrides"]):
        args += ["--set", s]
    capsys.readouterr()
    assert main(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["table1_rms_m"]["total"] == row["rms_total_m"]
    assert printed["max_error_m"] == row["max_error_m"]


@pytest.mark.slow  # a sweep
def test_tracking_degrades_monotonically_with_jitter(jitter_sweep):
    with open(jitter_sweep / "points.csv") as fh:
        pts = list(csv.DictReader(fh))
    assert [float(p["rig.jitter.high"]) for p in pts] == list(JITTER_HIGH)
    assert all(int(p["ok"]) == SEEDS for p in pts)
    mean = [float(p["rms_total_m_mean"]) for p in pts]
    p50 = [float(p["rms_total_m_p50"]) for p in pts]
    lat = [float(p["rms_lateral_m_mean"]) for p in pts]
    # a clear margin: each level at least 5 % worse than the one before, in mean and median
    for a, b in zip(mean, mean[1:]):
        assert b > 1.05 * a, mean
    for a, b in zip(p50, p50[1:]):
        assert b > 1.05 * a, p50
    assert lat[-1] > 1.1 * lat[0]
    # and seed by seed (the same sensor noise at every level)
    rows = _rows(jitter_sweep)
    by = {(r["rig.jitter.high"], r["seed"]): r["rms_total_m"] for r in rows}
    worse = sum(by[(JITTER_HIGH[-1], s)] > by[(JITTER_HIGH[0], s)] for s in range(1, SEEDS + 1))
    assert worse == SEEDS


@pytest.mark.slow  # a sweep
def test_outputs_summary_and_plots(jitter_sweep):
    info = json.loads((jitter_sweep / "sweep.json").read_text())
    assert info["runs_done"] == info["runs_planned"] == info["ok"] == 48
    assert info["interrupted"] is False and info["jobs"] == 2
    with open(jitter_sweep / "runs.csv") as fh:
        csv_rows = list(csv.DictReader(fh))
    pq_rows = _rows(jitter_sweep)
    assert len(csv_rows) == len(pq_rows)
    assert float(csv_rows[7]["rms_total_m"]) == pq_rows[7]["rms_total_m"]  # repr round-trips
    pts = pq.read_table(jitter_sweep / "points.parquet").to_pylist()
    assert len(pts) == 3
    vals = [r["rms_total_m"] for r in pq_rows if r["point"] == 1]
    p = pts[1]
    assert p["rms_total_m_mean"] == pytest.approx(np.mean(vals), rel=1e-12)
    assert p["rms_total_m_p5"] <= p["rms_total_m_p50"] <= p["rms_total_m_p95"] \
        <= p["rms_total_m_max"] == max(vals)
    for name in ("rms_vs_rig_jitter_high.png", "rms_distribution.png"):
        assert (jitter_sweep / name).stat().st_size > 20_000
    assert (jitter_sweep / "scenario.toml").is_file()


@pytest.mark.slow  # a sweep
def test_diverged_and_failed_runs_are_rows_with_their_seed(tmp_path):
    """A start 60 m off the path diverges at once; a jitter table the driver refuses makes
    the run raise. Both are rows, with their seed and reason; the others complete."""
    spec = SweepSpec("figure8", overrides=("run.duration=5", "run.command_path=driver",
                                           "rig.jitter.distribution=uniform"),
                     grid=parse_grid(["initial.offset=[0, 0, 0],[60.0, 0, 0]",
                                      "rig.jitter.high=0.01,-1"]),
                     seeds=(3, 4), jobs=2)
    res = execute(spec, tmp_path, progress=False, plots=True)
    rows = res.rows
    assert len(rows) == 8 and {r["seed"] for r in rows} == {3, 4}
    st = {(tuple(r["initial.offset"]), r["rig.jitter.high"], r["seed"]): r for r in rows}
    assert st[((0, 0, 0), 0.01, 3)]["status"] == "ok"
    bad = st[((60.0, 0, 0), 0.01, 4)]
    assert bad["status"] == "diverged" and bad["diverged"] and "tracking error" in bad["reason"]
    err = st[((0, 0, 0), -1, 3)]
    assert err["status"] == "error" and "low <= high" in err["reason"]
    assert err["rms_total_m"] is None
    assert res.info["ok"] == 2 and res.info["diverged"] == 2 and res.info["error"] == 4
    pts = {tuple(p["initial.offset"]) + (p["rig.jitter.high"],): p for p in res.points}
    assert pts[(60.0, 0, 0, 0.01)]["diverged"] == 2
    assert pts[(60.0, 0, 0, 0.01)]["rms_total_m_mean"] is None  # only ok runs are summarized
    assert pts[(0, 0, 0, 0.01)]["ok"] == 2
    # the CLI exits 1 when a run raised
    assert main(["sweep", "figure8", "--seeds", "1", "--jobs", "1", "--quiet", "--no-plots",
                 "--out", str(tmp_path / "cli"), "--set", "run.duration=2",
                 "--set", "run.command_path=driver", "--set", "rig.jitter.distribution=uniform",
                 "--grid", "rig.jitter.high=-1"]) == 1


@pytest.mark.parametrize("argv,match", [
    (["--grid", "current.speed"], "key=v1,v2"),
    (["--grid", "current.speed=0.1,,0.2"], "empty value"),
    (["--grid", "current.speed=0.1,0.1"], "repeated"),
    (["--grid", "current.speed=0.1", "--grid", "current.speed=0.2"], "given twice"),
    (["--grid", "run.seed=1,2"], "run.seed is set by the sweep"),
    (["--grid", "rig.clock=wall"], "no effect in process"),
    (["--grid", "rig.jitter.high=0.1,0.2"], "no effect on run.command_path=direct"),
    (["--grid", "controller.bogus=1"], "bogus"),
    (["--grid", "controller.beta_q=0.5,2.0"], "grid point controller.beta_q=2.0"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--jobs", "-1"], "--jobs"),
])
def test_bad_sweeps_are_one_error_line(argv, match, tmp_path, capsys):
    assert main(["sweep", "figure8", "--out", str(tmp_path), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and match in err, err
    assert not (tmp_path / "runs.csv").exists()


@pytest.mark.slow  # a `hil sweep` process
def test_ctrl_c_keeps_the_finished_rows(tmp_path):
    """SIGINT to the sweep process (not its workers) mid-sweep: exit 130, the finished rows
    in runs.csv and runs.parquet, sweep.json says interrupted."""
    out = tmp_path / "cut"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "sweep", "figure8", "--seeds", "200", "--jobs", "2",
         "--set", "run.duration=10", "--no-plots", "--out", str(out)],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        rows_csv = out / "runs.csv"
        wait_for(lambda: rows_csv.exists() and len(rows_csv.read_text().splitlines()) >= 4,
                 120.0, "3 finished rows in runs.csv (header + 3 lines)")
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    info = json.loads((out / "sweep.json").read_text())
    assert info["interrupted"] is True and 3 <= info["runs_done"] < 200
    rows = _rows(out)
    assert len(rows) == info["runs_done"] and all(r["status"] == "ok" for r in rows)
    assert "INTERRUPTED" in stdout


def test_point_summary_counts_without_runs():
    grid = parse_grid(["current.speed=0.1,0.2"])
    rows = [{"point": 0, "current.speed": 0.1, "status": "ok",
             **{m: 1.0 for m in STAT_METRICS}},
            {"point": 0, "current.speed": 0.1, "status": "error",
             **dict.fromkeys(STAT_METRICS)}]
    pts = point_summary(rows, grid, n_points=2)
    assert pts[0]["runs"] == 2 and pts[0]["ok"] == 1 and pts[0]["error"] == 1
    assert pts[0]["rms_total_m_mean"] == pts[0]["rms_total_m_max"] == 1.0
    assert pts[1]["runs"] == 0 and pts[1]["rms_total_m_mean"] is None


def test_spec_rejects_bad_values():
    with pytest.raises(ScenarioError, match="at least one seed"):
        SweepSpec("figure8", seeds=())
    with pytest.raises(ScenarioError, match="repeat"):
        SweepSpec("figure8", seeds=(1, 1))
    with pytest.raises(ScenarioError, match="key=value"):
        SweepSpec("figure8", overrides=("run.duration",))


def test_prepare_lists_runs_and_seeds_the_jitter_on_the_driver_path_only():
    spec = SweepSpec("figure8", overrides=("rig.jitter.distribution=constant",
                                           "rig.jitter.delay=0.02"),
                     grid=parse_grid(["run.command_path=direct,driver"]), seeds=(7, 8))
    tasks = spec.prepare()
    assert [(t.point, t.seed) for t in tasks] == [(0, 7), (0, 8), (1, 7), (1, 8)]
    assert tasks[0].params == (("run.command_path", "direct"),)
    assert "rig.jitter.seed=7" not in tasks[0].overrides
    assert tasks[3].overrides[-2:] == ("run.seed=8", "rig.jitter.seed=8")
    pinned = SweepSpec("figure8", overrides=("run.command_path=driver", "rig.jitter.seed=3"),
                       seeds=(1, 2)).prepare()
    assert all(t.overrides[-1].startswith("run.seed=") for t in pinned)


@pytest.mark.slow  # a sweep
def test_reseeded_runs_equal_fresh_loads_with_a_jitter_schedule(tmp_path):
    """A scenario file whose schedule changes the jitter mid-run: the worker's reseeded
    scenario (schedule included) gives the rows of fresh single runs."""
    src = (ROOT / "hil" / "scenarios" / "figure8.toml").read_text()
    f = tmp_path / "sched.toml"
    f.write_text(src + '\n[[schedule]]\nt = 3.0\nset = { "rig.jitter.high" = 0.2 }\n')
    spec = SweepSpec(str(f), overrides=("run.duration=6", "run.command_path=driver",
                                        "rig.jitter.distribution=uniform",
                                        "rig.jitter.high=0.02"), seeds=(1, 2, 3), jobs=1)
    rows = execute(spec, tmp_path / "out", progress=False, plots=False).rows
    for r in rows:
        s = run(load_scenario(f, parse_overrides(json.loads(r["overrides"])))).summary
        assert r["rms_total_m"] == s["table1_rms_m"]["total"]
        assert r["drv_frames_dropped_jitter"] == s["driver"]["counters"]["frames.dropped_jitter"]
    assert len({r["rms_total_m"] for r in rows}) == 3
