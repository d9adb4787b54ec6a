"""PNG plots of a run directory, after the paper's Figures 13-17."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.results.metrics import path_frame_errors, table1, table1_row
from hil.results.rundir import read_timeseries

__all__ = ["write_report"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _changes(run_dir: Path) -> list[tuple[float, str]]:
    """(t, label) of each accepted parameter change of the run (summary ``param_changes``)."""
    import json

    p = run_dir / "summary.json"
    try:
        events = json.loads(p.read_text()).get("param_changes") or []
    except (OSError, ValueError):
        return []
    out = []
    for e in events:
        if e.get("outcome") != "accepted" or not isinstance(e.get("t"), (int, float)):
            continue
        names = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                          for k, v in (e.get("new") or {}).items())
        out.append((float(e["t"]), f"{e.get('node', '?')}: {names}"[:60]))
    return out


def write_report(run_dir: str | Path) -> list[Path]:
    """Write path3d, positions, errors, responses and actuators PNGs; return their paths.
    Accepted parameter changes (live or scheduled) are marked on the time plots."""
    run_dir = Path(run_dir)
    c = read_timeseries(run_dir)
    plt = _plt()
    t = c["t"]
    out: list[Path] = []
    changes = _changes(run_dir)

    def mark(axs) -> None:
        for i, a in enumerate(axs):
            for tc, label in changes:
                a.axvline(tc, color="C2", lw=0.8, ls=":")
                if i == 0:
                    a.annotate(label, (tc, 1.0), xycoords=("data", "axes fraction"),
                               rotation=90, va="top", ha="right", fontsize=6, color="C2")

    def save(fig, name: str) -> None:
        p = run_dir / f"{name}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        out.append(p)

    m = table1(c)
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(c["ref_x"], c["ref_y"], c["ref_z"], "k--", lw=1, label="desired")
    ax.plot(c["x"], c["y"], c["z"], "C0", lw=1.2, label="actual")
    ax.set_xlabel("x north [m]")
    ax.set_ylabel("y east [m]")
    ax.set_zlabel("z down [m]")
    ax.invert_zaxis()
    ax.legend()
    ax.set_title(table1_row(m), fontsize=8)
    save(fig, "path3d")

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for a, k in zip(axs, "xyz"):
        a.plot(t, c[f"ref_{k}"], "k--", lw=1, label="desired")
        a.plot(t, c[k], "C0", lw=1, label="actual")
        a.set_ylabel(f"{k} [m]")
        a.grid(alpha=0.3)
    axs[0].legend(loc="upper right")
    axs[-1].set_xlabel("t [s]")
    mark(axs)
    save(fig, "positions")

    e = path_frame_errors(c)
    fig, axs = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    names = ("along-track ^Dx_e", "lateral ^Dy_e", "vertical ^Dz_e")
    for a, (i, name) in zip(axs, enumerate(names)):
        a.plot(t, e[:, i], "C0", lw=1)
        a.set_ylabel(f"{name} [m]", fontsize=8)
        a.grid(alpha=0.3)
    axs[3].plot(t, np.linalg.norm(e, axis=1), "C3", lw=1)
    axs[3].set_ylabel("|^D eta_e| [m]", fontsize=8)
    axs[3].grid(alpha=0.3)
    axs[-1].set_xlabel("t [s]")
    axs[0].set_title(table1_row(m), fontsize=8)
    mark(axs)
    save(fig, "errors")

    deg = 180 / np.pi

    def pairs(name, rows, first, second, height):
        """One panel per signal: ``first`` (dashed/orange) against ``second`` (blue)."""
        fig, axs = plt.subplots(len(rows), 1, figsize=(9, height), sharex=True)
        (pa, la, sa), (pb, lb) = first, second
        for a, (k, label, scale) in zip(axs, rows):
            a.plot(t, c[f"{pa}{k}"] * scale, sa, lw=1, label=la)
            a.plot(t, c[f"{pb}{k}"] * scale, "C0", lw=0.8, label=lb)
            a.set_ylabel(label)
            a.grid(alpha=0.3)
        axs[0].legend(loc="upper right")
        axs[-1].set_xlabel("t [s]")
        mark(axs)
        save(fig, name)

    pairs("responses", (("u", "u [m/s]", 1.0), ("theta", "theta [deg]", deg),
                        ("q", "q [deg/s]", deg), ("psi", "psi [deg]", deg),
                        ("r", "r [deg/s]", deg)),
          ("ref_", "desired", "k--"), ("meas_", "measured"), 10)
    pairs("actuators", (("n", "n [rpm]", 1.0), ("delta_s", "delta_s [deg]", deg),
                        ("delta_r", "delta_r [deg]", deg)),
          ("cmd_", "command", "C1"), ("act_", "applied"), 7)
    return out
