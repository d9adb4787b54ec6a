"""The rows of a sweep on disk as they finish, never all in memory, and read back to resume.

While a sweep runs, each finished row is

- appended to ``runs.csv`` (flushed: ``tail -f`` shows the sweep, completion order), and
- buffered, then written as one Parquet file of ``parts/`` every :data:`PART_ROWS` rows or
  :data:`PART_S` seconds (written under a temporary name and renamed: a part is whole or
  absent, so a sweep killed with SIGKILL loses at most the rows of its last seconds).

A row key is its ``index`` (its place in the sweep's run list). The store refuses a second row
of an index it holds (counted in :attr:`RowStore.duplicates`): a task that a cluster ran twice,
or a row that a resumed sweep already had, is written once.

:meth:`RowStore.finish` makes the final files: ``runs.parquet`` (one row group per
:data:`WINDOW` indices) and ``runs.csv``, both sorted by index, written window by window from the
parts (memory: one window, not the sweep), and hands each window's statistics columns to the
caller. The parts are removed only after both files are in place. Opening a store with
``resume=True`` moves a finished ``runs.parquet`` back among the parts, so a resumed sweep
ends with one file holding the old rows and the new.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["RowStore", "column_types", "csv_value", "read_rows", "PART_ROWS", "PART_S", "WINDOW"]

PART_ROWS = 1024  # rows per part file, at most
PART_S = 10.0  # s: a part is written at least this often while rows come in
WINDOW = 16384  # indices per window of the final sort (and row group of runs.parquet)

_FLOAT_PREFIXES = ("rms_", "chatter_", "sat_")
_FLOATS = {"max_error_m", "duration_s", "wall_s", "cpu_s"}
_STRINGS = {"status", "reason", "command_path", "overrides"}
_BOOLS = {"diverged"}


def column_types(run_columns: Sequence[str], grid: Mapping[str, Sequence[Any]]
                 ) -> dict[str, str]:
    """Arrow type names (``int64``, ``float64``, ``bool``, ``string``) of the run columns and
    the grid keys (from their values: lists and mixed kinds are stored as JSON text)."""
    out: dict[str, str] = {}
    for key, values in grid.items():
        kinds = {type(v) for v in values}
        if kinds == {bool}:
            out[key] = "bool"
        elif kinds == {int}:
            out[key] = "int64"
        elif kinds <= {int, float}:
            out[key] = "float64"
        elif kinds == {str}:
            out[key] = "string"
        else:
            out[key] = "json"
    for c in run_columns:
        if c in out:
            continue
        if c in _STRINGS:
            out[c] = "string"
        elif c in _BOOLS:
            out[c] = "bool"
        elif c in _FLOATS or c.startswith(_FLOAT_PREFIXES):
            out[c] = "float64"
        else:
            out[c] = "int64"
    return out


def _arrow_schema(types: Mapping[str, str]) -> Any:
    import pyarrow as pa

    kinds = {"int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(),
             "string": pa.string(), "json": pa.string()}
    return pa.schema([(c, kinds[t]) for c, t in types.items()])


def csv_value(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


class RowStore:
    """Rows of one sweep directory: ``add`` as they finish, ``finish`` at the end.

    ``columns`` is the order of the files' columns, ``types`` their :func:`column_types`,
    ``total`` the number of runs planned (row keys are ``0 .. total-1``)."""

    def __init__(self, run_dir: str | Path, columns: Sequence[str], types: Mapping[str, str],
                 total: int, resume: bool = False) -> None:
        self.run_dir = Path(run_dir)
        self.columns = list(columns)
        self.types = {c: types[c] for c in self.columns}
        self._schema = _arrow_schema(self.types)
        self._json_cols = [c for c, t in self.types.items() if t == "json"]
        self.total = total
        self.parts = self.run_dir / "parts"
        self.done = np.zeros(total, dtype=bool)
        self.count = 0  # rows held (old and new)
        self.bad = 0  # of them, not ok (diverged or error)
        self.resumed = 0  # rows found on disk when opened
        self.duplicates = 0  # rows refused: their index was held already
        self._buf: list[dict[str, Any]] = []
        self._last_part = time.monotonic()
        self._seq = 0
        self.parts.mkdir(parents=True, exist_ok=True)
        if resume:
            self._reopen()
        else:
            for old in self.parts.glob("part-*.parquet"):
                old.unlink()
        journal = self.run_dir / "runs.csv"
        fresh = not (resume and journal.exists())
        self._fh = open(journal, "w" if fresh else "a", newline="")
        self._csv = csv.writer(self._fh)
        if fresh:
            self._csv.writerow(self.columns)
            self._fh.flush()

    # ------------------------------------------------------------------ while running

    def has(self, index: int) -> bool:
        return bool(self.done[index])

    def add(self, row: Mapping[str, Any]) -> bool:
        """Keep one finished row; False (and counted) if its index is held already."""
        i = int(row["index"])
        if not 0 <= i < self.total:
            raise ValueError(f"row index {i} outside the sweep's 0..{self.total - 1}")
        if self.done[i]:
            self.duplicates += 1
            return False
        self.done[i] = True
        self.count += 1
        self.bad += row.get("status") != "ok"
        self._buf.append({c: row.get(c) for c in self.columns})
        self._csv.writerow(csv_value(row.get(c)) for c in self.columns)
        self._fh.flush()
        if len(self._buf) >= PART_ROWS or time.monotonic() - self._last_part >= PART_S:
            self.flush()
        return True

    def flush(self) -> None:
        """Write the buffered rows as one part (whole or not at all)."""
        self._last_part = time.monotonic()
        if not self._buf:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        rows = self._buf
        if self._json_cols:
            rows = [{**r, **{c: None if r[c] is None else json.dumps(r[c])
                             for c in self._json_cols}} for r in rows]
        table = pa.Table.from_pylist(rows, schema=self._schema)
        path = self._next_part()
        tmp = path.with_suffix(".tmp")
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
        self._buf = []

    def _next_part(self) -> Path:
        while True:
            self._seq += 1
            p = self.parts / f"part-{self._seq:06d}.parquet"
            if not p.exists():
                return p

    # ------------------------------------------------------------------ resume

    def _reopen(self) -> None:
        import pyarrow.parquet as pq

        for tmp in self.parts.glob("*.tmp"):  # a part being written when the sweep died
            tmp.unlink()
        final = self.run_dir / "runs.parquet"
        if final.exists():
            os.replace(final, self._next_part())
        for p in sorted(self.parts.glob("part-*.parquet")):
            t = pq.read_table(p, columns=["index", "status"])
            for i, st in zip(t.column("index").to_pylist(), t.column("status").to_pylist()):
                if 0 <= i < self.total and not self.done[i]:
                    self.done[i] = True
                    self.count += 1
                    self.bad += st != "ok"
        self.resumed = self.count

    # ------------------------------------------------------------------ the end

    def close(self) -> None:
        self.flush()
        if not self._fh.closed:
            self._fh.close()

    def finish(self, on_window: Callable[[dict[str, np.ndarray]], None] | None = None,
               stat_columns: Iterable[str] = ()) -> None:
        """``runs.parquet`` and ``runs.csv`` sorted by index, from the parts, one window of
        :data:`WINDOW` indices at a time; ``on_window`` gets each window's ``stat_columns``
        (numpy arrays, sorted by index, NaN for nulls). Then the parts are removed."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.close()
        stat_columns = list(stat_columns)
        spans = []
        for p in sorted(self.parts.glob("part-*.parquet")):
            idx = pq.read_table(p, columns=["index"]).column("index").to_numpy()
            if idx.size:
                spans.append((p, int(idx.min()), int(idx.max())))
        tmp_pq = self.run_dir / "runs.parquet.tmp"
        tmp_csv = self.run_dir / "runs.csv.tmp"
        writer = pq.ParquetWriter(tmp_pq, self._schema, compression="zstd")
        try:
            with open(tmp_csv, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(self.columns)
                for lo in range(0, max(self.total, 1), WINDOW):
                    hi = lo + WINDOW
                    tables = []
                    for p, a, b in spans:
                        if b < lo or a >= hi:
                            continue
                        t = pq.read_table(p)
                        i = t.column("index").to_numpy()
                        tables.append(t.filter(pa.array((i >= lo) & (i < hi))))
                    if not tables:
                        continue
                    t = pa.concat_tables(tables)
                    i = t.column("index").to_numpy()
                    order = np.argsort(i, kind="stable")
                    _, first = np.unique(i[order], return_index=True)  # one row per index
                    t = t.take(pa.array(order[first]))
                    if t.num_rows == 0:
                        continue
                    writer.write_table(t)
                    for batch in t.to_batches(4096):
                        for r in batch.to_pylist():
                            for c in self._json_cols:
                                if r[c] is not None:
                                    r[c] = json.loads(r[c])
                            w.writerow(csv_value(r[c]) for c in self.columns)
                    if on_window is not None:
                        on_window({c: _numpy(t.column(c)) for c in stat_columns})
        finally:
            writer.close()
        os.replace(tmp_pq, self.run_dir / "runs.parquet")
        os.replace(tmp_csv, self.run_dir / "runs.csv")
        shutil.rmtree(self.parts)


def _numpy(col: Any) -> np.ndarray:
    import pyarrow as pa

    if pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
        return col.cast(pa.float64()).fill_null(math.nan).to_numpy()
    return np.asarray(col.to_pylist(), dtype=object)


def read_rows(run_dir: str | Path, json_columns: Iterable[str] = ()) -> list[dict[str, Any]]:
    """The rows of ``runs.parquet`` as dicts (JSON-text columns decoded)."""
    import pyarrow.parquet as pq

    rows = pq.read_table(Path(run_dir) / "runs.parquet").to_pylist()
    cols = list(json_columns)
    for r in rows:
        for c in cols:
            if r.get(c) is not None:
                r[c] = json.loads(r[c])
    return rows
