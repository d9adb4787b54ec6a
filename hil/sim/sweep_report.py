"""What a sweep makes of its rows: per-point statistics and plots, from columns.

The columns (``point``, ``status`` and :data:`STAT_METRICS`, one entry per row, sorted by
index) are all a sweep keeps of its rows in memory, and only at the end
(:class:`StatColumns`, filled window by window by :meth:`hil.sim.sweep_store.RowStore.finish`):
about a hundred bytes a run.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from hil.stats import percentile

if TYPE_CHECKING:
    from hil.sim.sweep import GridAxis

__all__ = ["STAT_METRICS", "STATISTICS", "STAT_COLUMNS", "StatColumns", "summarise",
           "write_plots"]

STAT_METRICS = ("rms_along_m", "rms_lateral_m", "rms_vertical_m", "rms_total_m", "max_error_m",
                "chatter_rudder_deg", "chatter_stern_deg", "sat_thruster_magnitude",
                "sat_stern_magnitude", "sat_rudder_magnitude")
STATISTICS = ("mean", "p5", "p50", "p95", "max")
STAT_COLUMNS = ("point", "status", *STAT_METRICS)


class StatColumns:
    """:data:`STAT_COLUMNS` of a sweep's rows, gathered window by window."""

    def __init__(self) -> None:
        self._parts: dict[str, list[np.ndarray]] = {c: [] for c in STAT_COLUMNS}

    def add(self, window: Mapping[str, np.ndarray]) -> None:
        for c in STAT_COLUMNS:
            self._parts[c].append(np.asarray(window[c]))

    def get(self) -> dict[str, np.ndarray]:
        out = {}
        for c, parts in self._parts.items():
            kind = object if c == "status" else float
            out[c] = np.concatenate(parts) if parts else np.zeros(0, dtype=kind)
        return out

    @staticmethod
    def of_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {"status": np.asarray([r["status"] for r in rows],
                                                           dtype=object)}
        for c in STAT_COLUMNS:
            if c != "status":
                out[c] = np.asarray([math.nan if r[c] is None else r[c] for r in rows],
                                    dtype=float)
        return out


def _stats(values: np.ndarray) -> dict[str, float | None]:
    a = values[np.isfinite(values)]
    if a.size == 0:
        return dict.fromkeys(STATISTICS)
    s = sorted(a.tolist())
    p5, p50, p95 = (percentile(s, q, presorted=True) for q in (0.05, 0.5, 0.95))
    return {"mean": float(a.mean()), "p5": p5, "p50": p50, "p95": p95, "max": float(a.max())}


def summarise(cols: Mapping[str, np.ndarray], grid: Sequence["GridAxis"],
              points: Sequence[Sequence[tuple[str, Any]] | None],
              ) -> list[dict[str, Any]]:
    """Per grid point (``points[p]``: its (key, value) pairs, or None when unknown): its
    values, run counts by status, and :data:`STATISTICS` of each of :data:`STAT_METRICS`
    over its ``ok`` runs (diverged and failed runs only counted)."""
    point = cols["point"].astype(np.int64)
    status = cols["status"]
    order = np.argsort(point, kind="stable")  # within a point: the rows' order (by index)
    sp = point[order]
    out = []
    for p, values in enumerate(points):
        lo, hi = np.searchsorted(sp, p, "left"), np.searchsorted(sp, p, "right")
        sel = order[lo:hi]
        st = status[sel]
        ok = sel[st == "ok"]
        d: dict[str, Any] = {"point": p}
        if values is not None and sel.size:
            d.update(dict(values))
        d.update(runs=int(sel.size), ok=int(ok.size),
                 diverged=int(np.count_nonzero(st == "diverged")),
                 error=int(np.count_nonzero(st == "error")))
        for m in STAT_METRICS:
            for k, v in _stats(cols[m][ok]).items():
                d[f"{m}_{k}"] = v
        out.append(d)
    return out


# --------------------------------------------------------------------------- plots

_RMS = (("rms_along_m", "along-track"), ("rms_lateral_m", "lateral"),
        ("rms_vertical_m", "vertical"), ("rms_total_m", "total"))


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _hashable(v: Any) -> str:
    return json.dumps(v, sort_keys=True, default=str)


def _label(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def write_plots(run_dir: str | Path, cols: Mapping[str, np.ndarray],
                grid: Sequence["GridAxis"]) -> list[Path]:
    """``rms_vs_<key>.png`` for each grid key (median and p5-p95 of each Table-1 RMS over the
    seeds, one line per combination of the other keys, every run as a dot) and
    ``rms_distribution.png`` (histograms over all completed runs)."""
    run_dir = Path(run_dir)
    plt = _plt()
    out: list[Path] = []
    ok = cols["status"] == "ok"
    bad = int(ok.size - np.count_nonzero(ok))
    n_ok = int(np.count_nonzero(ok))
    point = cols["point"][ok].astype(np.int64)
    # each point's index along every axis (the grid's order: the last axis fastest)
    combos_all = list(itertools.product(*(range(len(a.values)) for a in grid)))
    idx = np.asarray(combos_all, dtype=np.int64).reshape(len(combos_all), len(grid))
    for ai, axis in enumerate(grid):
        others = [j for j in range(len(grid)) if j != ai]
        key_of = {p: _hashable([grid[j].values[idx[p, j]] for j in others])
                  for p in np.unique(point).tolist()}
        combos = sorted(set(key_of.values()))
        if len(combos) > 8:  # too many lines: pool the other keys
            others = []
            key_of = dict.fromkeys(key_of, _hashable([]))
            combos = [_hashable([])]
        combo_of_row = np.asarray([combos.index(key_of[p]) for p in point.tolist()],
                                  dtype=np.int64)
        value_of_row = idx[point, ai] if point.size else np.zeros(0, dtype=np.int64)
        xs = list(axis.values)
        fig, axs = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
        for ax, (metric, title) in zip(axs.flat, _RMS):
            metric_ok = cols[metric][ok]
            for ci, combo in enumerate(combos):
                xv, med, lo, hi = [], [], [], []
                for i, v in enumerate(xs):
                    vals = metric_ok[(combo_of_row == ci) & (value_of_row == i)]
                    if not vals.size:
                        continue
                    st = _stats(vals)
                    x = float(v) if axis.numeric else float(i)
                    xv.append(x)
                    med.append(st["p50"])
                    lo.append(st["p5"])
                    hi.append(st["p95"])
                    ax.plot([x] * vals.size, vals, ".", color=f"C{ci}", alpha=0.25, ms=4)
                name = ", ".join(f"{grid[j].key}={_label(c)}"
                                 for j, c in zip(others, json.loads(combo)))
                ax.plot(xv, med, "-o", color=f"C{ci}", lw=1.5, ms=4,
                        label=(name or "median") + " (p5-p95 band)")
                ax.fill_between(xv, lo, hi, color=f"C{ci}", alpha=0.15)
            ax.set_title(f"{title} RMS")
            ax.set_ylabel("m")
            ax.grid(alpha=0.3)
            if not axis.numeric:
                ax.set_xticks(range(len(xs)), [_label(v) for v in xs])
        for ax in axs[1]:
            ax.set_xlabel(axis.key)
        axs[0, 0].legend(fontsize=7)
        fig.suptitle(f"Table-1 RMS vs {axis.key} ({n_ok} runs"
                     + (f"; {bad} diverged/failed, not shown" if bad else "") + ")", fontsize=10)
        p = run_dir / f"rms_vs_{axis.key.replace('.', '_')}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        out.append(p)
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (metric, title) in zip(axs.flat, _RMS):
        vals = cols[metric][ok]
        vals = vals[np.isfinite(vals)]
        if vals.size:
            ax.hist(vals, bins=min(30, max(5, vals.size // 3)), color="C0", alpha=0.8)
        ax.set_title(f"{title} RMS over {vals.size} runs")
        ax.set_xlabel("m")
        ax.grid(alpha=0.3)
    p = run_dir / "rms_distribution.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    out.append(p)
    return out
