"""``hil recover RUN_DIR``: make a run whose launcher died whole again.

A launcher killed mid-run (SIGKILL, a power cut, the OOM killer) leaves ``run.mcap`` without
its summary section and footer (the indexed readers of the mcap library refuse it; its chunks
up to the last one written are intact) and no ``summary.json``. The nodes stop by themselves
(``supervisor_lost``) and write their final counters. This module reads every record the cut
recording still holds (streaming), writes them into a complete recording in its place, and
builds ``summary.json`` and ``timeseries.parquet`` from them — through the same
:class:`~hil.rig.summary.Collector` and :func:`~hil.rig.summary.build_summary` the launcher
uses, with each node's final diag file over its last diag message as the launcher does.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from hil.results.rundir import final_diag_path, write_summary
from hil.rig.recorder import McapRecorder, read_mcap
from hil.rig.summary import SPOOL_PREFIX, Collector, build_summary
from hil.rig.supervisor import NODE_ORDER, NodeReport
from hil.transport.messages import TopicDecoder
from hil.transport.topics import TOPICS

__all__ = ["recover", "RecoverError", "recording_complete"]


class RecoverError(ValueError):
    pass


def recording_complete(path: Path) -> bool:
    """Whether an MCAP file has its summary section (an indexed reader can open it)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:
        return False


def recover(run_dir: str | Path, force: bool = False) -> dict[str, Any]:
    """Rewrite a cut ``run.mcap`` into a complete one (when it is cut) and write the run's
    summary from the recording. Returns the summary (``summary["recovered"]`` says what was
    done). A finished run (complete recording and ``summary.json``) is left alone unless
    ``force``."""
    from hil.scenario.loader import load_scenario

    d = Path(run_dir)
    rec_path, scen_path = d / "run.mcap", d / "scenario.toml"
    for p in (scen_path, rec_path):
        if not p.is_file():
            raise RecoverError(f"{d} is not a rig run directory: no {p.name}")
    complete = recording_complete(rec_path)
    if complete and (d / "summary.json").is_file() and not force:
        raise RecoverError(f"{d}: the run is whole (run.mcap complete, summary.json written); "
                           f"--force rebuilds the summary anyway")
    scn = load_scenario(scen_path)
    by_key = {t.key(scn.rig.vehicle): t for t in TOPICS}
    for stale in d.glob(f"{SPOOL_PREFIX}*"):  # the dead launcher's scratch files
        stale.unlink()
    col = Collector(d)
    tmp = d / "run.mcap.recovering"
    out = None if complete else McapRecorder(tmp)
    n = skipped = written = 0
    first = last = None
    try:
        for topic, t_ns, msg in read_mcap(rec_path):
            n += 1
            first = t_ns if first is None else min(first, t_ns)
            last = t_ns if last is None else max(last, t_ns)
            if topic == "/can":
                if out is not None:
                    try:
                        out.write_can(int(msg["id"]), bytes.fromhex(msg["data"]), t_ns,
                                      bool(msg.get("extended")))
                        written += 1
                    except (KeyError, TypeError, ValueError):
                        skipped += 1
                continue
            t = by_key.get(topic)
            if t is None:
                skipped += 1
                continue
            if out is not None:
                out.write(topic, t.message, msg, t_ns)
                written += 1
            try:
                col.ingest(t, msg, 0.0)
            except (KeyError, TypeError, ValueError):  # a record cut inside its fields
                skipped += 1
    except BaseException:
        col.close()
        if out is not None:
            out.close()
            tmp.unlink(missing_ok=True)
        raise
    if out is not None:
        out.close()
        os.replace(tmp, rec_path)
    for name in NODE_ORDER:  # a node's last counters, written as it stopped, over its diag
        try:
            col.diag[name] = json.loads(final_diag_path(d, name).read_text())
        except (OSError, ValueError):
            pass
    try:
        pids = json.loads((d / "pids.json").read_text())
    except (OSError, ValueError):
        pids = {}
    reports = {name: NodeReport(name, pid=int(pids.get(name, 0) or 0)) for name in NODE_ORDER}
    wall = (last - first) / 1e9 if first is not None and last is not None else 0.0
    summary = build_summary(scn, col, TopicDecoder(), reports, wall, d)
    summary["interrupted"] = True  # the launcher never ended this run
    summary["recovered"] = {
        "recording_was_complete": complete, "messages": n, "skipped": skipped,
        "rewritten": written,
        "nodes_saw_their_supervisor_lost": sorted(
            name for name, diag in col.diag.items()
            if diag.get("counters", {}).get("supervisor_lost"))}
    write_summary(d, summary)
    return summary
