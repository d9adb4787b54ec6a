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

__all__ = ["CaseResult", "collect", "run_file", "write_junit", "CampaignError"]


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


def run_file(path: Path, out_dir: Path, overrides: dict[str, Any] | None = None) -> CaseResult:
    """Run one scenario file and check it; never raises for the file's own problems."""
    from hil.scenario.loader import ScenarioError, load_scenario

    res = CaseResult(path, path.stem)
    t0 = time.monotonic()
    try:
        scn = load_scenario(path, overrides)
    except (ScenarioError, ValueError, OSError) as e:
        res.error = f"cannot load: {e}"
        return res
    return run_scenario(scn, out_dir / path.stem, res, t0)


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
            on_result: Callable[[CaseResult], None] | None = None) -> list[CaseResult]:
    out = []
    for f in files:
        r = run_file(f, out_dir, overrides)
        out.append(r)
        if on_result is not None:
            on_result(r)
    return out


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
