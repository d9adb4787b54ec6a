"""``hil test PATH... [--junit FILE]``: run scenario files, check what they expect, report.

Each file runs as its ``[run] mode`` says (``sim``: ``hil sim``, in process; ``launch``: the
four-process rig, with its ``[[fault]]`` campaign), into ``OUT/<file stem>/``; then its
``[expect]`` and the shared invariants are checked from that run directory
(hil/campaign/expect.py). One row per file; JUnit XML with one test case per file, a failure
naming each broken expectation with its evidence, so any CI shows them.
"""

from __future__ import annotations

import glob
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from hil.campaign.expect import Check, evaluate

__all__ = ["CaseResult", "collect", "run_file", "run_all", "slot_overrides", "write_junit",
           "CampaignError"]


class CampaignError(ValueError):
    pass


@dataclass
class CaseResult:
    path: Path
    name: str
    mode: str = ""
    checks: list[Check] = field(default_factory=list)
    error: str = ""  # the file could not be loaded or run
    seconds: float = 0.0
    run_dir: Path | None = None

    @property
    def ok(self) -> bool:
        return not self.error and all(c.ok for c in self.checks)


def collect(paths: list[str]) -> list[Path]:
    """Scenario files of the arguments: files, folders (their ``*.toml``, sorted) and globs."""
    out: list[Path] = []
    for p in paths:
        hits = sorted(glob.glob(p)) if any(c in p for c in "*?[") else [p]
        if not hits:
            raise CampaignError(f"no scenario file matches {p!r}")
        for h in hits:
            q = Path(h)
            if q.is_dir():
                found = sorted(q.glob("*.toml"))
                if not found:
                    raise CampaignError(f"{q}: no *.toml scenario files")
                out += found
            elif q.is_file():
                out.append(q)
            else:
                raise CampaignError(f"no scenario file {str(q)!r}")
    return out


def run_file(path: Path, out_dir: Path, overrides: dict[str, Any] | None = None,
             slot: int | None = None) -> CaseResult:
    """Run one scenario file and check it; never raises for the file's own problems.
    ``slot`` k (``hil test -j``): a launch run of its own, on :func:`slot_overrides`."""
    from hil.scenario.files import merge_overrides
    from hil.scenario.loader import ScenarioError, load_scenario

    res = CaseResult(path, path.stem)
    t0 = time.monotonic()
    try:
        scn = load_scenario(path, overrides)
        if slot is not None and scn.mode == "launch":
            scn = load_scenario(path, merge_overrides(overrides or {},
                                                      slot_overrides(scn.rig, slot)))
    except CampaignError as e:
        res.error = str(e)
        return res
    except (ScenarioError, ValueError, OSError) as e:
        res.error = f"cannot load: {e}"
        return res
    return run_scenario(scn, out_dir / path.stem, res, t0)


SLOT_PORTS = 10  # Zenoh ports between two parallel runs' bases (a rig listens on 4)


def slot_overrides(rig: Any, slot: int) -> dict[str, Any]:
    """``rig`` overrides that give parallel run ``slot`` (0, 1, ...) a rig of its own: its
    Zenoh ports from ``rig.zenoh_port + SLOT_PORTS * slot``, a CAN group of its own and the
    bus's port + ``slot``. A :class:`CampaignError` for a rig that cannot be copied: explicit
    Zenoh endpoints, or a bus other than udp_multicast (a kernel or hardware bus is one for
    every run on the machine)."""
    from hil.transport.can.config import BusConfig, unique_udp_channel

    zen = dict(rig.zenoh or {})
    fixed = [k for k in ("connect/endpoints", "listen/endpoints") if k in zen]
    if fixed or rig.zenoh_config:
        raise CampaignError(f"hil test -j: a run with its own Zenoh endpoints "
                            f"({', '.join(fixed) or 'rig.zenoh_config'}) cannot run beside "
                            f"others; run it with -j 1")
    bus = BusConfig.from_dict(dict(rig.can))
    if bus.interface != "udp_multicast":
        raise CampaignError(f"hil test -j: a run on a {bus.interface} bus ({bus.channel}) "
                            f"shares it with every other run; run it with -j 1")
    port = rig.zenoh_port + SLOT_PORTS * slot
    if port > 65535 - 8:
        raise CampaignError(f"hil test -j: slot {slot} would listen on Zenoh port {port}")
    return {"rig": {"zenoh_port": port, "can": {"channel": unique_udp_channel(slot),
                                                "port": bus.port + slot}}}


def run_scenario(scn: Any, run_dir: Path, res: CaseResult, t0: float) -> CaseResult:
    """Run a loaded scenario into ``run_dir`` and check it into ``res``."""
    res.mode = scn.mode
    res.run_dir = run_dir
    try:
        if scn.mode == "launch":
            from hil.rig.supervisor import launch

            summary = launch(scn, run_dir, progress=False).summary
        else:
            from hil.results.rundir import write_run
            from hil.sim.runner import run

            r = run(scn)
            run_dir.mkdir(parents=True, exist_ok=True)
            write_run(run_dir, scn.raw, r.summary, r.columns)
            summary = r.summary
        res.checks = evaluate(scn, run_dir, summary)
    except Exception as e:  # the rig could not run it: a failed test, with the reason
        res.error = f"{type(e).__name__}: {e}"
    res.seconds = time.monotonic() - t0
    return res


def run_all(files: list[Path], out_dir: Path, overrides: dict[str, Any] | None = None,
            on_result: Callable[[CaseResult], None] | None = None,
            jobs: int = 1) -> list[CaseResult]:
    """Every file's result, in the files' order; ``on_result`` as each one ends. ``jobs`` > 1:
    that many at once, each in a worker process of its own with a rig of its own
    (:func:`slot_overrides`; a worker keeps its slot from run to run)."""
    if jobs < 1:
        raise CampaignError(f"jobs must be >= 1, got {jobs}")
    if jobs == 1 or len(files) < 2:
        out = []
        for f in files:
            r = run_file(f, out_dir, overrides)
            out.append(r)
            if on_result is not None:
                on_result(r)
        return out
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")  # a clean interpreter: no Zenoh thread forked
    slots = ctx.Queue()
    for k in range(jobs):
        slots.put(k)
    results: dict[int, CaseResult] = {}
    with ProcessPoolExecutor(max_workers=min(jobs, len(files)), mp_context=ctx,
                             initializer=_take_slot, initargs=(slots,)) as pool:
        futs = {pool.submit(_run_in_slot, f, out_dir, overrides): i
                for i, f in enumerate(files)}
        for fut in as_completed(futs):
            i = futs[fut]
            try:
                r = fut.result()
            except Exception as e:  # the worker itself died: that file failed, saying so
                r = CaseResult(files[i], files[i].stem, error=f"{type(e).__name__}: {e}")
            results[i] = r
            if on_result is not None:
                on_result(r)
    return [results[i] for i in range(len(files))]


_SLOT: int | None = None  # this worker process's slot (hil test -j)


def _take_slot(slots: Any) -> None:
    global _SLOT
    _SLOT = slots.get()


def _run_in_slot(path: Path, out_dir: Path, overrides: dict[str, Any] | None) -> CaseResult:
    return run_file(path, out_dir, overrides, slot=_SLOT)


def row(r: CaseResult) -> str:
    verdict = "ok" if r.ok else "FAIL"
    broken = r.error or "; ".join(f"{c.name}: {c.evidence}" for c in r.checks if not c.ok)
    return f"{verdict:<5} {r.name:<32} {r.mode or '-':<7} {r.seconds:6.1f} s  " \
           f"{len(r.checks)} checks{'  ' + broken if broken else ''}"


def write_junit(results: list[CaseResult], path: str | Path) -> None:
    """JUnit XML: a ``testsuite`` ``hil test`` with one ``testcase`` per scenario file."""
    suite = ET.Element("testsuite", name="hil test", tests=str(len(results)),
                       failures=str(sum(1 for r in results if not r.ok and not r.error)),
                       errors=str(sum(1 for r in results if r.error)),
                       time=f"{sum(r.seconds for r in results):.3f}")
    for r in results:
        case = ET.SubElement(suite, "testcase", classname=f"scenarios.{r.path.parent.name}",
                             name=r.name, file=str(r.path), time=f"{r.seconds:.3f}")
        if r.error:
            ET.SubElement(case, "error", message=r.error[:500]).text = r.error
        elif not r.ok:
            bad = [c for c in r.checks if not c.ok]
            ET.SubElement(case, "failure", message="; ".join(c.name for c in bad),
                          type="expectation").text = "\n".join(
                f"{c.name}: {c.evidence}" for c in bad)
        ET.SubElement(case, "system-out").text = "\n".join(
            f"{'ok' if c.ok else 'FAIL'} {c.name}: {c.evidence}" for c in r.checks) + (
            f"\nrun directory: {r.run_dir}" if r.run_dir else "")
    ET.indent(suite)
    Path(path).write_text(ET.tostring(suite, encoding="unicode", xml_declaration=True) + "\n")
