"""hil sweep on a Dask cluster, streamed rows and --resume (issue 18).

The cluster is the distributed package's own: a ``dask scheduler`` and ``dask worker``
processes started here on 127.0.0.1, on ports chosen here, ended by PID."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from hil.cli import main
from hil.scenario.loader import ScenarioError
from hil.sim import cluster
from hil.sim.sweep import SweepSpec, execute, parse_grid, resume_spec
from hil.sim.sweep_store import RowStore, column_types
from hil.testing import DaskCluster, reserve_ports, wait_for

ROOT = Path(__file__).resolve().parent.parent
# the acceptance's 16 runs: 2 grid points x 8 seeds, 30 s of the default scenario each
SWEEP = ["figure8", "--seeds", "8", "--grid", "current.speed=0.1,0.3",
         "--set", "run.duration=30"]
MACHINE = ("wall_s", "cpu_s")  # the only columns that are the machine's, not the run's


def _same(row):
    return {k: v for k, v in row.items() if k not in MACHINE}


def _rows(out):
    return pq.read_table(Path(out) / "runs.parquet").to_pylist()


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    c = DaskCluster(tmp_path_factory.mktemp("dask"))
    try:
        c.add_worker("w1")
        c.add_worker("w2")
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    """The same 16 runs on this machine's pool: what every cluster sweep must give."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    assert main(["sweep", *SWEEP, "--jobs", "2", "--quiet", "--no-plots", "--out",
                 str(out)]) == 0
    return _rows(out)


@pytest.mark.slow  # a cluster and two sweeps
def test_a_sweep_on_the_cluster_gives_the_local_pools_rows(dask_cluster, local_rows, tmp_path,
                                                           capsys):
    out = tmp_path / "dask"
    assert main(["sweep", *SWEEP, "--scheduler", dask_cluster.address, "--quiet",
                 "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"on the Dask cluster at {dask_cluster.address} (2 workers, 2 threads)" in said
    rows = _rows(out)
    assert [r["index"] for r in rows] == list(range(16))
    assert [_same(r) for r in rows] == [_same(r) for r in local_rows]
    assert all(r["status"] == "ok" for r in rows)
    info = json.loads((out / "sweep.json").read_text())
    assert info["state"] == "done" and info["scheduler"] == dask_cluster.address
    assert info["workers"] == ["w1", "w2"] and info["duplicates_dropped"] == 0
    assert info["fingerprint"] == cluster.fingerprint()
    assert not (out / "parts").exists()  # folded into runs.parquet
    assert (out / "rms_vs_current_speed.png").stat().st_size > 0
    # runs.csv holds the same rows, sorted
    lines = (out / "runs.csv").read_text().splitlines()
    assert len(lines) == 17 and lines[1].split(",")[1] == "0"


@pytest.mark.slow  # a cluster sweep with a worker killed under it
def test_a_worker_killed_mid_sweep_loses_no_row_and_duplicates_none(dask_cluster, local_rows,
                                                                      tmp_path):
    dask_cluster.add_worker("victim")
    victim = dask_cluster.workers()["victim"]
    killed = []

    def on_row(row):
        # kill the victim while it runs a task: that task must be run again elsewhere
        if not killed and dask_cluster.client.processing(workers=[victim]).get(victim):
            p = dask_cluster.procs["victim"]
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
            killed.append(len(rows_seen))
        rows_seen.append(row["index"])

    rows_seen: list[int] = []
    spec = SweepSpec("figure8", overrides=("run.duration=30",),
                     grid=parse_grid(["current.speed=0.1,0.3"]), seeds=tuple(range(1, 9)))
    res = execute(spec, tmp_path / "killed", progress=False, plots=False,
                  scheduler=dask_cluster.address, on_row=on_row)
    dask_cluster.procs.pop("victim")
    assert killed and killed[0] < 15, "the victim never held a task while rows came in"
    rows = res.rows
    assert sorted(rows_seen) == list(range(16))  # every row handed on once
    assert [r["index"] for r in rows] == list(range(16))
    assert [_same(r) for r in rows] == [_same(r) for r in local_rows]
    assert res.info["duplicates_dropped"] == 0 and res.info["error"] == 0
    wait_for(lambda: "victim" not in dask_cluster.workers(), 60.0, "the victim's removal")


@pytest.mark.slow  # a `hil sweep` process interrupted, then resumed on the cluster
def test_an_interrupted_sweep_resumes_to_the_uninterrupted_rows(dask_cluster, local_rows,
                                                                 tmp_path):
    out = tmp_path / "cut"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "sweep", *SWEEP, "--scheduler", dask_cluster.address,
         "--no-plots", "--out", str(out)],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        journal = out / "runs.csv"
        wait_for(lambda: journal.exists() and len(journal.read_text().splitlines()) >= 9, 120.0,
                 "8 finished rows in runs.csv")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    first = {r["index"]: r for r in _rows(out)}
    info = json.loads((out / "sweep.json").read_text())
    assert info["state"] == "interrupted" and 8 <= len(first) == info["runs_done"] < 16
    assert main(["sweep", "--resume", str(out), "--scheduler", dask_cluster.address,
                 "--quiet", "--no-plots"]) == 0
    rows = _rows(out)
    assert [_same(r) for r in rows] == [_same(r) for r in local_rows]
    # the rows of the first session were kept, not run again (their wall times are theirs)
    assert all(rows[i]["wall_s"] == r["wall_s"] for i, r in first.items())
    info = json.loads((out / "sweep.json").read_text())
    assert info["state"] == "done" and info["runs_resumed"] == len(first)
    assert info["runs_done"] == 16 and info["duplicates_dropped"] == 0


@pytest.mark.slow  # a worker started from another copy of the code
def test_a_worker_with_other_code_is_refused_by_name(dask_cluster, tmp_path, capsys):
    copy = tmp_path / "other"
    for pkg in ("controller", "plant", "drivers", "hil"):
        shutil.copytree(ROOT / pkg, copy / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    with open(copy / "controller" / "gains.py", "a") as fh:
        fh.write("\n# a change the client does not have\n")
    dask_cluster.add_worker("odd-one", pythonpath=copy)
    try:
        out = tmp_path / "refused"
        assert main(["sweep", *SWEEP, "--scheduler", dask_cluster.address, "--quiet",
                     "--no-plots", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: workers run other code") and "odd-one" in err, err
        assert "source" in err and "w1" not in err and "w2" not in err
        assert not (out / "runs.csv").exists()  # refused before any run
    finally:
        dask_cluster.stop("odd-one")


@pytest.mark.slow  # a worker with other code joins while the sweep runs
def test_a_worker_with_other_code_joining_mid_sweep_stops_it_with_the_rows_kept(
        dask_cluster, tmp_path):
    copy = tmp_path / "other"
    for pkg in ("controller", "plant", "drivers", "hil"):
        shutil.copytree(ROOT / pkg, copy / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "plant" / "extra.py").write_text("# a file the client does not have\n")
    joined = []

    def on_row(row):
        if not joined:
            joined.append(True)
            dask_cluster.add_worker("late-odd", pythonpath=copy)

    spec = SweepSpec("figure8", overrides=("run.duration=30",), seeds=tuple(range(1, 65)))
    out = tmp_path / "late"
    try:
        with pytest.raises(cluster.ClusterError, match="late-odd") as e:
            execute(spec, out, progress=False, plots=False, scheduler=dask_cluster.address,
                    on_row=on_row)
        assert "--resume" in str(e.value)
        info = json.loads((out / "sweep.json").read_text())
        assert info["state"] == "refused" and "late-odd" in info["refused"]
        assert 1 <= info["runs_done"] < 64 and len(_rows(out)) == info["runs_done"]
    finally:
        dask_cluster.stop("late-odd")


@pytest.mark.slow  # the scheduler named by the scenario file
def test_the_scenarios_sweep_section_names_the_scheduler(dask_cluster, tmp_path):
    src = (ROOT / "hil" / "scenarios" / "figure8.toml").read_text()
    f = tmp_path / "on-cluster.toml"
    f.write_text(src + f'\n[sweep]\nscheduler = "{dask_cluster.address}"\n')
    out = tmp_path / "s"
    assert main(["sweep", str(f), "--seeds", "2", "--set", "run.duration=5", "--quiet",
                 "--no-plots", "--out", str(out)]) == 0
    info = json.loads((out / "sweep.json").read_text())
    assert info["scheduler"] == dask_cluster.address and info["runs_done"] == 2
    # and --scheduler "" runs it on the local pool
    out2 = tmp_path / "s2"
    assert main(["sweep", str(f), "--seeds", "2", "--set", "run.duration=5", "--quiet",
                 "--no-plots", "--scheduler", "", "--out", str(out2)]) == 0
    assert json.loads((out2 / "sweep.json").read_text())["scheduler"] is None
    assert [_same(r) for r in _rows(out2)] == [_same(r) for r in _rows(out)]


@pytest.mark.slow  # a cluster of its own, whose worker a run kills
def test_a_run_that_kills_its_worker_is_an_error_row(tmp_path):
    """With no failure allowed, the scheduler gives up on a task whose worker died
    (KilledWorker): the row is an error row naming it, and the sweep goes on."""
    c = DaskCluster(tmp_path, {"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"})
    try:
        c.add_worker("doomed")
        from hil.sim.sweep import RunTask, _error_row

        tasks = [RunTask(0, 0, (), 1, ("run.seed=1",))]
        rows = []
        # the task is os._exit(3): the worker process ends under it
        cluster.run_tasks(c.client, os._exit, tasks, args_of=lambda t: (3,), take=rows.append,
                          error_row=_error_row)
        assert len(rows) == 1 and rows[0]["status"] == "error"
        assert rows[0]["reason"].startswith("KilledWorker"), rows[0]["reason"]
        assert rows[0]["index"] == 0 and rows[0]["seed"] == 1
        c.procs.pop("doomed").wait(timeout=30)
    finally:
        c.close()


# --------------------------------------------------------------------------- no cluster


def test_bad_scheduler_addresses_are_one_error_line(tmp_path, capsys, monkeypatch):
    for addr, match in (("http://127.0.0.1:1", "SCHEME://HOST:PORT"),
                        ("127.0.0.1:8786", "SCHEME://HOST:PORT")):
        assert main(["sweep", "figure8", "--scheduler", addr, "--quiet",
                     "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and match in err and err.count("\n") == 1, err
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    port = reserve_ports(1)  # nobody listens there
    assert main(["sweep", "figure8", "--scheduler", f"tcp://127.0.0.1:{port}", "--quiet",
                 "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "cannot reach the Dask scheduler" in err, err
    assert not (tmp_path / "y" / "runs.csv").exists()
    with pytest.raises(ScenarioError, match="sweep.scheduler must be"):
        main(["--debug", "sim", "figure8", "--set", "sweep.scheduler=8786"])


def _store(tmp_path, total=10, resume=False):
    cols = ["index", "point", "seed", "status", "rms_total_m", "overrides", "wall_s"]
    return RowStore(tmp_path, cols, column_types(cols, {}), total, resume=resume)


def _row(i, status="ok"):
    return {"index": i, "point": 0, "seed": i + 1, "status": status,
            "rms_total_m": 0.1 * i if status == "ok" else None,
            "overrides": json.dumps([f"run.seed={i + 1}"]), "wall_s": 1.5}


def test_the_store_keeps_one_row_per_index_and_sorts_at_the_end(tmp_path):
    store = _store(tmp_path)
    for i in (3, 1, 3, 0, 2, 1):
        store.add(_row(i))
    assert store.count == 4 and store.duplicates == 2
    store.flush()
    store.add(_row(5, "error"))
    seen = []
    store.finish(seen.append, ["point", "rms_total_m"])
    rows = _rows(tmp_path)
    assert [r["index"] for r in rows] == [0, 1, 2, 3, 5]
    assert rows[4]["status"] == "error" and rows[4]["rms_total_m"] is None
    assert [len(w["point"]) for w in seen] == [5]
    lines = (tmp_path / "runs.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in lines] == ["index", "0", "1", "2", "3", "5"]
    assert not (tmp_path / "parts").exists()
    with pytest.raises(ValueError, match="outside"):
        _store(tmp_path / "b").add(_row(10))


def test_a_store_reopened_after_a_kill_has_the_written_parts_only(tmp_path):
    store = _store(tmp_path)
    for i in range(4):
        store.add(_row(i))
    store.flush()  # a part on disk
    store.add(_row(7))  # buffered only: lost with the process
    store._fh.close()  # the process dies here (no finish)
    (tmp_path / "parts" / "part-999999.tmp").write_bytes(b"half a file")
    again = _store(tmp_path, resume=True)
    assert again.resumed == 4 and [again.has(i) for i in (0, 3, 7)] == [True, True, False]
    assert not list((tmp_path / "parts").glob("*.tmp"))
    again.add(_row(7))
    again.add(_row(2))  # a row it had: refused
    again.finish()
    assert [r["index"] for r in _rows(tmp_path)] == [0, 1, 2, 3, 7]
    assert again.duplicates == 1
    # a finished sweep reopened: its runs.parquet is one of the parts again
    third = _store(tmp_path, resume=True)
    assert third.resumed == 5
    third.add(_row(9))
    third.finish()
    assert [r["index"] for r in _rows(tmp_path)] == [0, 1, 2, 3, 7, 9]


def test_resume_refuses_other_scenarios_other_code_and_new_arguments(tmp_path, capsys):
    src = (ROOT / "hil" / "scenarios" / "figure8.toml").read_text()
    f = tmp_path / "s.toml"
    f.write_text(src)
    out = tmp_path / "sweep"
    assert main(["sweep", str(f), "--seeds", "2", "--set", "run.duration=2", "--jobs", "1",
                 "--quiet", "--no-plots", "--out", str(out)]) == 0
    assert resume_spec(out).seeds == (1, 2)
    assert main(["sweep", "--resume", str(out), "--grid", "current.speed=0.1", "--quiet"]) == 2
    assert "do not give --grid" in capsys.readouterr().err
    info = json.loads((out / "sweep.json").read_text())
    info["fingerprint"]["numpy"] = "0.0"
    (out / "sweep.json").write_text(json.dumps(info))
    with pytest.raises(ScenarioError, match="numpy '0.0'"):
        resume_spec(out)
    f.write_text(src.replace("speed = 0.1 ", "speed = 0.2 "))
    assert f.read_text() != src
    with pytest.raises(ScenarioError, match="changed since the sweep started"):
        resume_spec(out)
    with pytest.raises(ScenarioError, match="not a sweep directory"):
        resume_spec(tmp_path)


def test_fingerprint_names_the_code_and_the_packages():
    fp = cluster.fingerprint()
    assert fp["auv-hil"] == "0.1.0" and len(fp["source"]) == 16
    for pkg in ("numpy", "scipy", "distributed", "dask", "python-can", "cantools"):
        assert fp[pkg], pkg
    # a worker with the same code answers the task; one with other code says who it is
    from hil.sim.sweep import RunTask

    task = RunTask(0, 0, (), 1, ("run.duration=1", "run.seed=1"))
    other = {**fp, "source": "0" * 16}
    said = cluster.checked_task(len, other, task)
    assert said["__mismatch__"] == "this process"
    assert said["diff"] == {"source": (fp["source"], "0" * 16)}  # (the worker's, the client's)
    assert cluster.checked_task(len, fp, task) == len(task)


def test_a_sweep_without_a_grid_plots_its_distribution(tmp_path):
    spec = SweepSpec("figure8", overrides=("run.duration=2",), seeds=(1, 2), jobs=1)
    res = execute(spec, tmp_path, progress=False, plots=True)
    assert [p.name for p in res.plots] == ["rms_distribution.png"]
    assert res.plots[0].stat().st_size > 0
    assert res.points[0]["runs"] == 2 and res.points[0]["ok"] == 2
