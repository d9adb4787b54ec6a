"""pytest plugin: the ``socketcan``-marked tests on a real kernel's vcan0, wherever the suite runs.

Loaded by ``tests/conftest.py``. After collection (and after ``-m``/``-k`` deselection) the
socketcan tests are

- run **natively** where ``AF_CAN`` works and ``vcan0`` is up (a user's Linux host with
  ``modprobe vcan``, or inside the guest itself);
- otherwise run **inside one QEMU guest** (hil/vm/guest.py), booted once per session on the first
  such test: each is replaced by a proxy with the same node id that reports the guest's
  outcome — pass, skip with its reason, or failure with the guest's traceback;
- otherwise **skipped** with the reason (no kernel CAN here, and no guest: no QEMU, not Linux,
  nothing prepared — ``hil vm prepare``).

``--vm=auto|off|require`` (or ``HIL_VM``) chooses: ``off`` never boots a guest, ``require``
fails the socketcan tests instead of skipping them when no guest can run (CI). The terminal
summary says where the socketcan tests ran and how many. ``HIL_VM_TIMEOUT`` (s, default 240)
bounds the guest run. Inside the guest, ``HIL_VM_PYTEST_REPORT`` names the JSON-lines file
each test's reports are appended to.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from hil.transport.can.config import socketcan_available
from hil.vm import guest as vm

MARK = "socketcan"
REPORT_ENV = "HIL_VM_PYTEST_REPORT"
MODES = ("auto", "off", "require")
DEFAULT_TIMEOUT = 240.0  # s of wall time for the whole guest run
_STATE = pytest.StashKey["_Plan"]()


class GuestTestFailure(Exception):
    """A test failed inside the guest (the message is the guest's report)."""


@dataclass(frozen=True)
class GuestOutcome:
    outcome: str  # passed | failed | skipped | xfailed
    text: str  # failure report or skip/xfail reason
    duration: float  # s inside the guest (setup + call + teardown)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.getgroup("hil-vm").addoption(
        "--vm", choices=MODES, default=None,
        help="socketcan tests without a native vcan0: auto = run them in a QEMU guest if one "
             "is prepared (hil vm prepare), else skip; off = skip; require = fail if no "
             "guest can run (default: $HIL_VM or auto)")


def _mode(config: pytest.Config) -> str:
    mode = config.getoption("--vm") or os.environ.get("HIL_VM", "auto")
    if mode not in MODES:
        raise pytest.UsageError(f"HIL_VM must be one of {', '.join(MODES)}, got {mode!r}")
    return mode


def _timeout() -> float:
    raw = os.environ.get("HIL_VM_TIMEOUT", str(DEFAULT_TIMEOUT))
    try:
        t = float(raw)
    except ValueError:
        t = float("nan")
    if not 0 < t < float("inf"):
        raise pytest.UsageError(f"HIL_VM_TIMEOUT must be a positive number of seconds, got "
                                f"{raw!r}")
    return t


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", f"{MARK}: runs on a real SocketCAN vcan0 (natively, or "
                                       f"in the hil vm QEMU guest)")
    report = os.environ.get(REPORT_ENV)
    if report:
        config.pluginmanager.register(_GuestReporter(Path(report)), "hil-vm-guest-reporter")
    config.stash[_STATE] = _Plan(config, _mode(config), in_guest=bool(report))


@pytest.hookimpl(trylast=True)  # after -m / -k deselection: only selected tests go to the guest
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config,
                                  items: list[pytest.Item]) -> None:
    config.stash[_STATE].plan(items)


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int,
                            config: pytest.Config) -> None:
    line = config.stash[_STATE].summary()
    if line:
        terminalreporter.write_sep("-", "socketcan")
        terminalreporter.write_line(line)


def guest_image(config: pytest.Config) -> vm.VmImage:
    """For tests that boot a guest themselves: the prepared image, or skip (fail under
    ``--vm=require``) with the reason."""
    plan = config.stash[_STATE]
    why = "the QEMU guest is off (--vm=off / HIL_VM=off)" if plan.mode == "off" else ""
    if plan.in_guest:
        why = "already inside the guest"
    if not why:
        try:
            return _usable_image()
        except vm.VmUnavailable as e:
            why = str(e)
    if plan.mode == "require" and not plan.in_guest:
        pytest.fail(f"no QEMU guest can run here (--vm=require): {why}")
    pytest.skip(why)


def _usable_image() -> vm.VmImage:
    if not sys.platform.startswith("linux"):
        raise vm.VmUnavailable(f"the guest needs a Linux host (this is {sys.platform})")
    cfg = vm.VmConfig()
    if shutil.which(cfg.qemu) is None:
        raise vm.VmUnavailable(f"{cfg.qemu} not found (apt-get install "
                               f"--no-install-recommends qemu-system-x86)")
    return vm.find_image(cfg)


class _Plan:
    """Where this session's socketcan tests run, and (guest) their outcomes."""

    def __init__(self, config: pytest.Config, mode: str, in_guest: bool) -> None:
        self.config, self.mode, self.in_guest = config, mode, in_guest
        self.where = ""  # native | guest | skipped | failed
        self.reason = ""
        self.nodeids: list[str] = []
        self.image: vm.VmImage | None = None
        self.outcomes: dict[str, GuestOutcome] | None = None
        self.run_error = ""
        self.run: vm.VmResult | None = None

    def plan(self, items: list[pytest.Item]) -> None:
        marked = [i for i in items if i.get_closest_marker(MARK)]
        self.nodeids = [i.nodeid for i in marked]
        if not marked:
            return
        ok, reason = socketcan_available("vcan0")
        if ok:
            self.where = "native"
            return
        if self.in_guest:  # the guest always has vcan0: something is wrong, say so
            self.where, self.reason = "skipped", f"vcan0 unusable in the guest: {reason}"
        elif self.mode == "off":
            self.where = "skipped"
            self.reason = f"{reason}; the QEMU guest is off (--vm=off / HIL_VM=off)"
        else:
            try:
                self.image = _usable_image()
                self.where = "guest"
            except vm.VmUnavailable as e:
                self.where = "failed" if self.mode == "require" else "skipped"
                self.reason = f"socketcan vcan0 unavailable here ({reason}) and no QEMU guest " \
                              f"({e})"
        if self.where == "skipped":
            for item in marked:
                item.add_marker(pytest.mark.skip(reason=self.reason))
            return
        index = {id(i): k for k, i in enumerate(items)}
        for item in marked:
            items[index[id(item)]] = VmProxyItem.from_parent(item.parent, name=item.name,
                                                             original=item, plan=self)

    # ----------------------------------------------------------------- the guest run

    def outcome(self, nodeid: str) -> GuestOutcome:
        if self.where == "failed":
            return GuestOutcome("failed", f"--vm=require: {self.reason}", 0.0)
        if self.outcomes is None:
            self._run_guest()
        assert self.outcomes is not None
        if nodeid in self.outcomes:
            return self.outcomes[nodeid]
        return GuestOutcome("failed", f"not reported by the guest: {self.run_error}", 0.0)

    def _run_guest(self) -> None:
        assert self.image is not None
        self.outcomes = {}
        results = Path(tempfile.mkdtemp(prefix="hil-vm-pytest-"))
        report = results / "report.jsonl"
        root = self.config.rootpath
        # Plugins are not auto-loaded in the guest (the entry-point scan and hypothesis'
        # plugin cost ~2-5 s of emulated CPU; @given works without the plugin); pytest-timeout
        # is loaded explicitly for the suite's `timeout` setting.
        plugins = ["-p", "pytest_timeout"] if importlib.util.find_spec("pytest_timeout") else []
        argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *plugins,
                "--durations=5", "--rootdir", str(root), *self.nodeids]
        keep = False
        try:
            try:
                self.run = vm.run(self.image, argv, results_dir=results, timeout=_timeout(),
                                  cwd=str(root), env={REPORT_ENV: str(report), "HIL_VM": "off",
                                                      "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"})
            except vm.VmError as e:
                self.run_error = str(e)
                keep = True
                return
            self.outcomes = parse_report(report.read_text() if report.exists() else "")
            r = self.run
            if r.timed_out:
                self.run_error = f"the guest was killed after {_timeout():g} s (HIL_VM_TIMEOUT)"
            elif len(self.outcomes) < len(self.nodeids):
                self.run_error = f"guest pytest exit {r.exit_code}"
            if self.run_error:
                keep = True
                self.run_error += (f"\n--- guest stdout (tail) ---\n{_tail(r.stdout)}"
                                   f"\n--- guest stderr (tail) ---\n{_tail(r.stderr)}"
                                   f"\n--- guest console (tail) ---\n{_tail(r.console)}")
        finally:
            if keep:
                self.run_error += f"\n(guest files kept in {results})"
            else:
                shutil.rmtree(results, ignore_errors=True)

    def summary(self) -> str:
        n = len(self.nodeids)
        if not n or self.in_guest:
            return ""
        if self.where == "native":
            return f"{n} socketcan tests ran natively on vcan0"
        if self.where in ("skipped", "failed"):
            return f"{n} socketcan tests {self.where}: {self.reason}"
        if self.outcomes is None:
            return f"{n} socketcan tests were to run in the QEMU guest; it was not started"
        counts: dict[str, int] = {}
        for nid in self.nodeids:
            o = self.outcomes.get(nid)
            key = o.outcome if o else "not reported"
            counts[key] = counts.get(key, 0) + 1
        ran = sum(counts.get(k, 0) for k in ("passed", "failed"))
        parts = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        img, r = self.image, self.run
        timing = (f"; guest run {r.wall_s:.1f} s (ready at {r.guest_ready_s or 0:.1f} s)"
                  if r else "")
        return (f"{ran} of {n} socketcan tests ran in the QEMU guest on a real vcan0 "
                f"(Linux {img.kernel_release if img else '?'}, {vm.accel()}): {parts}{timing}")


def _tail(text: str, lines: int = 30) -> str:
    return "\n".join(text.rstrip().splitlines()[-lines:])


def parse_report(jsonl: str) -> dict[str, GuestOutcome]:
    """Per node id, the outcome of the guest's setup/call/teardown reports (JSON lines)."""
    recs: dict[str, list[dict]] = {}
    for line in jsonl.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line cut by a killed guest
        if isinstance(rec, dict) and isinstance(rec.get("nodeid"), str):
            recs.setdefault(rec["nodeid"], []).append(rec)
    out = {}
    for nid, rs in recs.items():
        dur = sum(float(r.get("duration") or 0.0) for r in rs)
        failed = [r for r in rs if r.get("outcome") == "failed"]
        skipped = [r for r in rs if r.get("outcome") == "skipped"]
        if failed:
            text = "\n".join(f"[in the QEMU guest, {r.get('when')}]\n{r.get('longrepr', '')}"
                             for r in failed)
            out[nid] = GuestOutcome("failed", text, dur)
        elif skipped and skipped[0].get("wasxfail") is not None:
            out[nid] = GuestOutcome("xfailed", str(skipped[0]["wasxfail"]), dur)
        elif skipped:
            out[nid] = GuestOutcome("skipped", str(skipped[0].get("reason", "")), dur)
        elif any(r.get("when") == "call" and r.get("outcome") == "passed" for r in rs):
            out[nid] = GuestOutcome("passed", "", dur)
    return out


class VmProxyItem(pytest.Item):
    """Stands for a socketcan test that runs in the guest: same node id, markers, location."""

    def __init__(self, *, original: pytest.Item, plan: _Plan, **kw: Any) -> None:
        super().__init__(**kw)
        self.original = original
        self._plan = plan
        self.own_markers.extend(original.own_markers)
        self.keywords.update(original.keywords)

    def runtest(self) -> None:
        o = self._plan.outcome(self.nodeid)
        self.user_properties.append(("guest_duration_s", o.duration))
        if o.outcome == "skipped":
            pytest.skip(f"in the QEMU guest: {o.text}")
        if o.outcome == "xfailed":
            pytest.xfail(o.text)
        if o.outcome == "failed":
            raise GuestTestFailure(o.text)

    def repr_failure(self, excinfo: Any, style: Any = None) -> Any:
        if isinstance(excinfo.value, GuestTestFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo)

    def reportinfo(self) -> Any:
        return self.original.reportinfo()


class _GuestReporter:
    """Inside the guest: appends every test report to the results share, one JSON line each
    (flushed, so a killed guest leaves what had finished)."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "a", encoding="utf-8")

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        rec: dict[str, Any] = {"nodeid": report.nodeid, "when": report.when,
                               "outcome": report.outcome, "duration": report.duration,
                               "t": time.time()}
        if report.failed:
            rec["longrepr"] = str(report.longrepr)
        elif report.skipped:
            lr = report.longrepr
            reason = lr[2] if isinstance(lr, tuple) and len(lr) == 3 else str(lr)
            rec["reason"] = reason.removeprefix("Skipped: ")
            if hasattr(report, "wasxfail"):
                rec["wasxfail"] = report.wasxfail
        self._fh.write(json.dumps(rec) + "\n")
        self._fh.flush()

    def pytest_collectreport(self, report: pytest.CollectReport) -> None:
        if report.failed:  # a module that fails to import in the guest fails its tests
            self._fh.write(json.dumps({"collect_error": report.nodeid,
                                       "longrepr": str(report.longrepr)}) + "\n")
            self._fh.flush()

    def pytest_unconfigure(self) -> None:
        self._fh.close()
