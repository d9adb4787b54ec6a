"""Run directories: scenario copy, summary.json and the time series as Parquet."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tomli_w

from hil.transport.messages import json_safe

__all__ = ["make_run_dir", "write_run", "write_scenario", "write_summary", "write_timeseries",
           "read_timeseries", "read_summary"]


def make_run_dir(output: str | Path, name: str, out: str | Path | None = None) -> Path:
    """``out`` if given, else ``output/<name>-<UTC time>`` (made unique with a suffix)."""
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        return d
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    base = Path(output) / f"{name}-{stamp}"
    d, i = base, 1
    while d.exists():
        i += 1
        d = base.with_name(f"{base.name}-{i}")
    d.mkdir(parents=True)
    return d


def _toml_safe(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _toml_safe(v) for k, v in o.items() if v is not None}
    if isinstance(o, (list, tuple)):
        return [_toml_safe(v) for v in o]
    return o


def write_scenario(run_dir: Path, raw_scenario: Mapping[str, Any]) -> Path:
    p = run_dir / "scenario.toml"
    p.write_text("# resolved scenario of this run (defaults + file + --set)\n"
                 + tomli_w.dumps(_toml_safe(dict(raw_scenario))))
    return p


def write_summary(run_dir: Path, summary: Mapping[str, Any]) -> None:
    (run_dir / "summary.json").write_text(json.dumps(json_safe(dict(summary)), indent=2) + "\n")


def write_timeseries(run_dir: Path, columns: Mapping[str, np.ndarray]) -> None:
    table = pa.table({k: pa.array(np.asarray(v)) for k, v in columns.items()})
    pq.write_table(table, run_dir / "timeseries.parquet", compression="zstd")


def write_run(run_dir: Path, raw_scenario: Mapping[str, Any], summary: Mapping[str, Any],
              columns: Mapping[str, np.ndarray]) -> None:
    write_scenario(run_dir, raw_scenario)
    write_summary(run_dir, summary)
    write_timeseries(run_dir, columns)


def read_timeseries(run_dir: str | Path) -> dict[str, np.ndarray]:
    t = pq.read_table(Path(run_dir) / "timeseries.parquet")
    return {name: t.column(name).to_numpy() for name in t.column_names}


def read_summary(run_dir: str | Path) -> dict[str, Any]:
    return json.loads((Path(run_dir) / "summary.json").read_text())


def final_diag_path(run_dir: Path, node: str) -> Path:
    """Where a node leaves its last counters and stats as it stops
    (``hil.rig.node.RigNode.publish_diag``)."""
    return Path(run_dir) / f"{node}-diag.json"
