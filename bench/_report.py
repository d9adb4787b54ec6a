"""Shared by the benchmarks: machine facts and writing one section of docs/benchmarks.md."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import time
from pathlib import Path

DOC = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"
HEADER = (
    "# Benchmarks\n\nWritten by the scripts in `bench/`; each section is replaced when its "
    "script runs. Every percentile (p50, p95, p99) here, in the nodes' diag stats, "
    "`summary.json` and `hil sweep`'s `points.csv` is `hil.stats.percentile`: linear "
    "interpolation between the two closest ranks (Hyndman & Fan type 7, numpy's default).\n")


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import numpy
        npv = numpy.__version__
    except ImportError:
        npv = "-"
    return (f"{platform.node() or 'host'}: {cpu}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}, numpy {npv}, {platform.system()} {platform.release()}")


def load_average() -> str:
    """The 1/5/15-minute load average, as the benchmarks print it (``0.52/1.52/1.79``)."""
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def pct(xs, q: float) -> float:
    """The q-quantile of ``xs`` (NaN when empty): the rig's one percentile,
    :func:`hil.stats.percentile` (linear between the closest ranks)."""
    from hil.stats import percentile

    return percentile(xs, q)


def write_section(key: str, title: str, body: str) -> None:
    DOC.parent.mkdir(exist_ok=True)
    text = DOC.read_text() if DOC.exists() else HEADER
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=DOC.parent, timeout=5).stdout.strip() or "-"
    except (OSError, subprocess.SubprocessError):
        rev = "-"
    block = (f"<!-- bench:{key} -->\n## {title}\n\nMeasured {stamp} at commit `{rev}` on "
             f"{machine()}.\n\n{body.strip()}\n<!-- /bench:{key} -->\n")
    pat = re.compile(rf"<!-- bench:{key} -->.*?<!-- /bench:{key} -->\n", re.S)
    text = pat.sub(lambda _: block, text) if pat.search(text) else text.rstrip() + "\n\n" + block
    DOC.write_text(text)
