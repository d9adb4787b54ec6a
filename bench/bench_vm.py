"""hil vm: what the QEMU guest with a real vcan0 costs (budget: the socketcan tests in the guest
add <= 90 s to the test suite).

Measured: ``hil vm prepare`` with the cache in place (and, with ``--fresh``, from an empty
cache: the two .deb downloads included); a guest that runs ``true`` (wall time and the guest's
uptime when the command started); and the budget itself, as the wall time of
``pytest tests/test_canbus.py tests/test_vm.py`` with the guest minus the same with
``--vm=off`` (every socketcan test in one guest, plus the one guest boot of the sandbox test).
The load average is reported with each figure: these machines are shared.
Usage: ``python bench/bench_vm.py [--boots 3] [--fresh] [--no-write]``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from hil.vm import guest as vm  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BUDGET = 90.0  # s the in-guest part may add to the suite
SUITE = ["tests/test_canbus.py", "tests/test_vm.py"]


def load() -> str:
    return f"{os.getloadavg()[0]:.2f}"


def timed_pytest(*extra: str) -> tuple[float, str]:
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *SUITE,
                        *extra], cwd=ROOT, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    if r.returncode != 0:
        raise SystemExit(f"pytest {' '.join(extra)} failed:\n{r.stdout[-3000:]}")
    return wall, r.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boots", type=int, default=3, help="guest boots to time (default 3)")
    ap.add_argument("--fresh", action="store_true",
                    help="also prepare from an empty cache (downloads ~71 MB)")
    ap.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args()
    rows = []

    if args.fresh:
        with tempfile.TemporaryDirectory(prefix="bench-vm-cache-") as d:
            l0 = load()
            t0 = time.monotonic()
            vm.prepare(vm.VmConfig(cache_dir=Path(d)))
            rows.append(("`hil vm prepare`, empty cache (download + extraction + initramfs)",
                         f"{time.monotonic() - t0:.1f} s", l0))
    l0 = load()
    t0 = time.monotonic()
    img = vm.prepare()
    rows.append(("`hil vm prepare`, cached", f"{time.monotonic() - t0:.1f} s", l0))

    walls, readies = [], []
    l0 = load()
    with tempfile.TemporaryDirectory(prefix="bench-vm-run-") as d:
        for _ in range(args.boots):
            r = vm.run(img, ["true"], results_dir=d, timeout=120)
            if r.exit_code != 0:
                raise SystemExit(f"guest run failed: {r.console[-2000:]}")
            walls.append(r.wall_s)
            readies.append(r.guest_ready_s or float("nan"))
    rows.append((f"`hil vm run -- true`, {args.boots} boots: wall (guest ready at)",
                 " / ".join(f"{w:.1f} s ({g:.1f} s)" for w, g in zip(walls, readies)), l0))

    l0 = load()
    with_vm, out = timed_pytest()
    l1 = load()
    without, _ = timed_pytest("--vm=off")
    m = re.search(r"(\d+) of (\d+) socketcan tests ran in the QEMU guest.*?guest run ([\d.]+) s",
                  out)
    if not m or m.group(1) != m.group(2):
        raise SystemExit(f"the socketcan tests did not all run in the guest:\n{out[-2000:]}")
    added = with_vm - without
    rows.append((f"{m.group(2)} socketcan tests in one guest (the plugin's `guest run`)",
                 f"{float(m.group(3)):.1f} s", l0))
    rows.append((f"`pytest {' '.join(SUITE)}`: with the guest / `--vm=off`",
                 f"{with_vm:.1f} s / {without:.1f} s", f"{l0} / {l1}"))
    rows.append(("added by the guest (target <= 90 s)",
                 f"**{added:.1f} s** ({'within' if added <= BUDGET else 'OVER'} budget)", "-"))

    body = ("| what | time | load average (1 min) at start |\n|---|---|---|\n"
            + "\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows)
            + f"\n\nGuest: Linux {img.kernel_release} ({img.kernel_version}) under QEMU "
              f"{vm.accel().upper()}, {vm.VmConfig().cpus} vCPUs, {vm.VmConfig().memory_mb} MiB."
              f"\n\nReproduce: `python bench/bench_vm.py{' --fresh' if args.fresh else ''}`.")
    print(body)
    if not args.no_write:
        write_section("vm", "QEMU guest for the socketcan tests (`hil vm`)", body)
    return 0 if added <= BUDGET else 1


if __name__ == "__main__":
    sys.exit(main())
