"""What the launcher keeps of a run while it goes: per-step spools on disk, a bounded rest."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from hil.rig.summary import SPOOL_FIELDS, Collector, StepSpool, _aligned
from hil.stats import PerMinute
from hil.transport.topics import topic


def _truth(k, **over):
    msg = {f: float(k) for f in SPOOL_FIELDS["truth"]}
    msg.update(k=k, t=0.1 * k, **over)
    return msg


def test_a_spool_gives_back_one_row_per_step_the_last_that_came(tmp_path):
    sp = StepSpool(tmp_path / "s.bin", ("a", "b"))
    for k, a in ((2, 20.0), (0, 0.0), (1, 10.0), (2, 21.0)):  # step 2 re-sent
        sp.add({"k": k, "a": a, "b": None})  # a null (NaN in JSON) is NaN
    rows = sp.load()
    assert rows["k"].tolist() == [0, 1, 2] and rows["a"].tolist() == [0.0, 10.0, 21.0]
    assert all(math.isnan(b) for b in rows["b"])
    ks = np.array([0, 1, 2, 3])
    assert _aligned(rows, ks, "a", -1.0).tolist() == [0.0, 10.0, 21.0, -1.0]
    assert all(math.isnan(x) for x in _aligned(rows[:0], ks, "a"))  # a topic with no rows
    sp.close()
    assert not (tmp_path / "s.bin").exists()


def test_the_launchers_memory_does_not_grow_with_the_run(tmp_path):
    """It kept every message of every step (+2.5 MiB/min): now a step costs disk, not RAM."""
    col = Collector(tmp_path)
    truth, cmd = topic("plant", "truth"), topic("controller", "command")
    c = {f: 0.5 for f in SPOOL_FIELDS["command"]}

    def feed(a, b):
        for k in range(a, b):
            col.ingest(truth, _truth(k), 0.0)
            col.ingest(cmd, {**c, "k": k}, 0.0)

    feed(0, 1000)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    feed(1000, 21000)  # 20,000 steps: 33 min at 10 Hz
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert grown < 64 * 1024, f"{grown} bytes for 20,000 steps"
    assert col.steps["truth"].rows == 21000
    assert (tmp_path / ".steps-truth.bin").stat().st_size > 21000 * 8 * len(
        SPOOL_FIELDS["truth"]) * 0.99  # the steps went to disk
    rows = col.steps["truth"].load()
    assert rows["k"][-1] == 20999 and rows["t"][-1] == pytest.approx(2099.9)
    col.close()
    assert not list(tmp_path.glob(".steps-*"))
    col.ingest(truth, _truth(5), 0.0)  # a late message after the summary: ignored
    assert not list(tmp_path.glob(".steps-*"))


def test_per_minute_rows_close_each_window_and_show_the_open_one():
    pm = PerMinute(period=60.0)
    assert pm.rows() == []
    for i in range(120):  # 0.5 s apart: minute 0 has 0..59.5 s
        pm.add(1000.0 + 0.5 * i, float(i))
    pm.add(1000.0 + 185.0, 7.0)  # minute 3 (minute 2 had nothing: no row)
    rows = pm.rows()
    assert [r["minute"] for r in rows] == [0.0, 3.0]
    assert rows[0]["n"] == 120 and rows[0]["max"] == 119.0 and rows[0]["p50"] == 59.5
    assert rows[1] == {"minute": 3.0, "n": 1.0, "p50": 7.0, "p99": 7.0, "max": 7.0,
                       "partial": 1.0}
    with pytest.raises(ValueError):
        PerMinute(0.0)
