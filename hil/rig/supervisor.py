"""``hil launch``: start the four rig processes, record everything, supervise, summarize.

The launcher is a fifth Zenoh participant (connect-only) and a listener on the CAN bus: it
records every topic and frame into ``run.mcap``, shows a progress line, notices a node that
dies (its liveliness token goes, or its process exits) or hangs (its main topic goes stale),
stops everyone on Ctrl-C/SIGTERM or at the scenario's end, and writes ``summary.json``.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.results.rundir import final_diag_path, write_scenario, write_summary
from hil.rig.faults import FaultInjector
from hil.rig.node import RECORDER, SUPERVISOR_ENV
from hil.rig.plant import LOCKSTEP_TIMEOUT
from hil.rig.recorder import McapRecorder
from hil.rig.summary import Collector, build_summary
from hil.runtime import install_stop_handlers
from hil.scenario.actuation import driver_config
from hil.transport.auth import ENV as AUTH_ENV
from hil.transport.auth import REPLAY_WINDOW, ReplayGuard, Signer, new_key
from hil.transport.messages import TopicDecoder
from hil.transport.participant import Participant
from hil.transport.topics import TOPICS, alive_key, topic

__all__ = ["launch", "Supervisor", "LaunchResult", "NODE_ORDER"]

NODE_ORDER = ("devices", "driver", "controller", "plant")  # the plant waits for the others
FOREIGN = "foreign/"  # recording topic prefix of a message on a rig key the rig did not sign
# A node hangs when its output topic goes silent while its input still flows (a node whose
# input stopped is waiting, not hung). Each rule pairs an output with the input it answers,
# so a node is never blamed for a dead neighbour: the driver answers every command with
# ``applied`` (its ``feedback`` stops with the devices, who are then the ones named). The
# devices speak only CAN: their diag is the output.
HANG_RULES = {  # node: (output, input or None)
    "plant": ("plant/truth", None),
    "controller": ("controller/command", "plant/nav"),
    "driver": ("driver/applied", "controller/command"),
    "devices": ("devices/diag", None),
}


@dataclass
class NodeReport:
    name: str
    pid: int = 0
    returncode: int | None = None
    failed: str = ""  # "", "exited 1", "killed by signal 9", "liveliness lost", "hung"
    t_failed: float | None = None  # s since launch
    t_failed_unix: float | None = None  # time.time() when the failure was noticed
    restarts: int = 0  # times the launcher started it again ([rig.restart])
    restart_at: float | None = None  # monotonic time of the pending restart
    t_start: float = 0.0  # monotonic time its process was (last) started
    streak: int = 0  # restarts in a row, each failing within BACKOFF_RESET_S of its start


@dataclass
class LaunchResult:
    run_dir: Path
    summary: dict[str, Any]
    nodes: dict[str, NodeReport] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not any(n.failed for n in self.nodes.values()) and not self.summary.get(
            "diverged") and "bus_conflict" not in self.summary


HANG_PERIODS = 10  # a node whose main topic is silent for 10 of its periods hangs (>= 1 s)
FAILURE_GRACE = 3.0  # s the run goes on after a node failed, so the failsafe is recorded
STOP_GRACE = 5.0  # s a node has to exit after SIGTERM before it is killed
DUMP_WAIT = 0.5  # s for a node that did not stop to write its threads' stacks (SIGUSR1)
RESTART_STARTUP = 5.0  # s a restarted node has to speak before its silence is a hang
# s a restarted node must run before it fails for its back-off to start again from [rig.restart]
# backoff (a node that keeps failing at once waits twice as long each time; one that ran well
# for a while is not punished for the failures of long ago)
BACKOFF_RESET_S = 30.0
END_TOKEN_SLACK_S = 0.5  # s before its last step a plant's token may go at a clean end


def launch(scn: Any, run_dir: Path, progress: bool = True, hang_timeout: float | None = None,
           start_timeout: float = 30.0, view_port: int | None = None,
           view_max_rate: float | None = None) -> LaunchResult:
    """Run the scenario on the four-process rig (``hil launch``): see :class:`Supervisor`.
    ``view_port``: also serve it to Foxglove on that port (``hil launch --view``), at most
    ``view_max_rate`` messages a second per channel (None: hil view's default)."""
    return Supervisor(scn, run_dir, progress, hang_timeout, start_timeout, view_port,
                      view_max_rate).run()


class Supervisor:
    """Owns a rig run: start order, recording, failure detection (exit, liveliness, hang),
    the end of the run and the teardown, then the summary. One instance, one run."""

    def __init__(self, scn: Any, run_dir: Path, progress: bool = True,
                 hang_timeout: float | None = None, start_timeout: float = 30.0,
                 view_port: int | None = None, view_max_rate: float | None = None) -> None:
        self.scn, self.rig, self.run_dir = scn, scn.rig, Path(run_dir)
        self.view_port = view_port  # hil view beside the nodes (hil launch --view)
        self.view_max_rate = view_max_rate
        self.view: subprocess.Popen | None = None
        self.progress, self.hang_timeout, self.start_timeout = progress, hang_timeout, \
            start_timeout
        self.col = Collector(self.run_dir)
        self.dec = TopicDecoder()
        self.by_key = {t.key(self.rig.vehicle): t for t in TOPICS}
        self.reports = {n: NodeReport(n) for n in NODE_ORDER}
        self.lock = threading.Lock()
        self.lively: dict[str, bool] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self.standby: dict[str, subprocess.Popen] = {}  # node -> its next restart, waiting
        self.standby_due: dict[str, float] = {}  # node -> when its next standby starts
        self.finished = threading.Event()
        self.to_disk: queue.SimpleQueue = queue.SimpleQueue()
        self.t_launch = time.monotonic()
        self.rec: McapRecorder | None = None
        # after a failure the run goes on until the failsafe is complete on the wire: the
        # driver's watchdog and its ramp to neutral (or the devices' watchdog and spin-down)
        drv_cfg = driver_config(scn)[0]
        self.stop_ramp = drv_cfg.neutral_time  # s the driver's neutral ramp takes at most
        self.failure_grace = max(FAILURE_GRACE, drv_cfg.watchdog_timeout + self.stop_ramp + 0.5)
        self.fault_errors: list[str] = []
        self.fault_sent: list[dict] = []  # what each paced fault really sent
        self.restarts: list[dict[str, Any]] = []  # every restart: node, when, why
        self.hang_grace: dict[str, float] = {}  # node -> monotonic time its hang rule resumes
        self.env: dict[str, str] = {}
        self.planned: set[str] = set()  # nodes being restarted by a fault (not failures)
        self.unanswered: dict[str, float] = {}  # node -> first input since its last output
        # the run's key (hil.transport.auth): what the nodes sign with, so the recording tells
        # the rig's messages from anyone else's and the summary is computed from the rig's only
        self.run_key = new_key()
        self.signer = Signer(bytes.fromhex(self.run_key))
        self.foreign: dict[str, int] = {}  # samples on a rig key not signed by the rig
        self.replay_guards: dict[str, ReplayGuard] = {}

    # -- Zenoh callbacks (decode for supervision, queue for the recorder) -----------------
    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        t = self.by_key.get(key)
        now = time.monotonic()
        if t is None:
            return
        label = f"{t.node}/{t.name}"
        payload = sample.payload.to_bytes()
        att = sample.attachment
        mac = None if att is None else att.to_bytes()
        if not self.signer.verify(key, payload, mac) or self._replayed(key, mac):
            # not the rig's (or a replay of one of its messages): recorded apart (FOREIGN +
            # key) when it decodes, never summarized
            with self.lock:
                self.foreign[label] = self.foreign.get(label, 0) + 1
            msg = self.dec(f"foreign/{label}", t.message, payload)
            if msg is not None:
                self.to_disk.put((FOREIGN + key, t.message, msg, time.time_ns()))
            return
        msg = self.dec(label, t.message, payload)
        if msg is None:
            return
        self.to_disk.put((key, t.message, msg, time.time_ns()))  # JSON + MCAP off this thread
        with self.lock:
            self.col.ingest(t, msg, now)

    def _replayed(self, key: str, mac: bytes | None) -> bool:
        """A signed message seen before on this key (the nodes refuse it: so does the
        summary)."""
        guard = self.replay_guards.get(key)
        if guard is None:
            guard = self.replay_guards.setdefault(key, ReplayGuard(REPLAY_WINDOW))
        return mac is not None and guard.replayed(mac)

    def on_alive(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        put = str(sample.kind).endswith("PUT")
        with self.lock:
            was = self.lively.get(name)
            self.lively[name] = put
            r = self.reports.get(name)
            ending = self.finished.is_set() or self.col.clock_stop
            if r is not None and was and not put and not r.failed and not ending \
                    and name not in self.planned:
                self._fail(r, "liveliness lost")

    def _write_disk(self) -> None:
        """Encode and write the recording on its own thread: the Zenoh callback only decodes
        (for supervision) and queues, so publishers are never held up by the recorder."""
        assert self.rec is not None
        while True:
            item = self.to_disk.get()
            if item is None:
                return
            self.rec.write(*item)

    def _fail(self, r: NodeReport, why: str) -> None:
        r.failed, r.t_failed, r.t_failed_unix = why, time.monotonic() - self.t_launch, \
            time.time()

    def _limit(self, label: str) -> float:
        if self.hang_timeout is not None:
            return self.hang_timeout
        limit = max(1.0, HANG_PERIODS / topic(*label.split("/")).rate_hz)
        if label == "plant/truth" and self.rig.clock == "lockstep":
            # a lockstep plant waits up to LOCKSTEP_TIMEOUT for a step's feedback (a driver
            # restarting, or gone) before it steps without: waiting, not hung
            limit += LOCKSTEP_TIMEOUT
        return limit

    # -- the run ------------------------------------------------------------------------------
    def run(self) -> LaunchResult:
        rig, run_dir = self.rig, self.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        for name in NODE_ORDER:  # a reused directory: only this run's final diags count
            final_diag_path(run_dir, name).unlink(missing_ok=True)
        (run_dir / "can.log").unlink(missing_ok=True)  # the driver appends (a restart's too)
        scen_file = write_scenario(run_dir, self.scn.raw)
        self.rec = McapRecorder(run_dir / "run.mcap")
        writer = threading.Thread(target=self._write_disk, name="mcap-writer", daemon=True)
        writer.start()
        self.t_launch = time.monotonic()
        interrupted = False
        with Participant("launcher", rig, listen=False) as node:
            install_stop_handlers(node.stop)
            subs = [node.session.declare_subscriber(f"hil/{rig.vehicle}/**", self.on_sample),
                    node.session.liveliness().declare_subscriber(
                        alive_key(rig.vehicle, "*"), self.on_alive, history=True)]
            can_stop = threading.Event()
            can_thread = threading.Thread(target=_record_can, args=(rig, self.rec, can_stop),
                                          daemon=True)
            can_thread.start()
            ready = threading.Thread(target=self._announce_recorder, args=(node,),
                                     name="recorder-ready", daemon=True)
            injector = None
            if self.scn.faults:  # the scenario's [[fault]] campaign (hil/rig/faults.py)
                injector = FaultInjector(self.scn.faults, node.session, rig, self._pid,
                                         self._sim_time, threading.Event(),
                                         restart=self.restart_node, signer=self.signer)
                threading.Thread(target=injector.run, name="faults", daemon=True).start()
            try:
                self._start_nodes(scen_file)
                self._start_view(scen_file)
                ready.start()
                self._supervise(node.stop)
            finally:
                interrupted = node.stop.is_set()  # Ctrl-C / SIGTERM to the launcher
                with self.lock:  # no restart starts a node after this
                    self.finished.set()
                if injector is not None:  # a node it stopped is continued, to be stopped
                    injector.finish()
                    self.fault_errors = injector.errors
                    self.fault_sent = sorted(injector.sent, key=lambda r: r["t"])
                _stop_all({**self.procs, **{f"{n}-standby": p for n, p in
                                            self.standby.items()}}, self.stop_ramp + 1.0)
                if self.view is not None:  # after the nodes: it shows their end
                    _terminate([self.view])
                    _reap([self.view], STOP_GRACE)
                for name, p in self.procs.items():
                    if self.reports[name].returncode is None:
                        self.reports[name].returncode = p.returncode
                pr = self.reports["plant"]
                last_truth = self.col.last_seen.get("plant/truth", math.inf)
                if pr.returncode == 0 and pr.failed == "liveliness lost" and \
                        pr.t_failed is not None and \
                        self.t_launch + pr.t_failed >= last_truth - END_TOKEN_SLACK_S:
                    # its token went with a clean end of run (after its last step; a plant
                    # that lost it mid-run — stopped, starved — and then went on stays named)
                    pr.failed, pr.t_failed, pr.t_failed_unix = "", None, None
                can_stop.set()
                can_thread.join(timeout=2.0)
                for s in subs:
                    try:
                        s.undeclare()
                    except Exception:
                        pass
                if self.progress:
                    sys.stderr.write("\n")
        self.to_disk.put(None)
        writer.join(timeout=30.0)
        self.rec.close()
        for name in NODE_ORDER:  # a node's last counters, written as it stopped, over its diag
            try:
                self.col.diag[name] = json.loads(final_diag_path(run_dir, name).read_text())
            except (OSError, ValueError):
                pass
        summary = build_summary(self.scn, self.col, self.dec, self.reports,
                                time.monotonic() - self.t_launch, run_dir)
        summary["interrupted"] = interrupted
        if self.restarts:
            summary["restarts"] = self.restarts
        if self.scn.faults:
            summary["fault_errors"] = self.fault_errors
            summary["fault_sent"] = self.fault_sent
        summary["foreign_samples"] = dict(self.foreign)  # by key; recorded as FOREIGN + key
        write_summary(run_dir, summary)
        return LaunchResult(run_dir, summary, self.reports)

    def _pid(self, name: str) -> int | None:
        p = self.procs.get(name)
        return p.pid if p is not None and p.poll() is None else None

    def _sim_time(self) -> float:
        with self.lock:
            return self.col.last_t if self.col.started else -math.inf

    def _announce_recorder(self, node: Participant) -> None:
        """Once this session is linked to all four nodes (peer links are direct: a node the
        recorder is not linked to is not recorded), declare the ``recorder`` liveliness
        token the plant waits for before its first step (``--wait-recorder``). The links come
        up with each node's listener and Zenoh's connect retry, in any order."""
        while not self.finished.is_set() and not node.stop.is_set():
            try:
                linked = len(list(node.session.info.peers_zid()))
            except Exception:
                linked = 0
            if linked >= len(NODE_ORDER):
                self._recorder_token = node.session.liveliness().declare_token(
                    alive_key(self.rig.vehicle, RECORDER))
                return
            self.finished.wait(0.02)

    def _start_nodes(self, scen_file: Path) -> None:
        """Each node as ``python -m hil.cli node NAME``, in NODE_ORDER (the plant, last,
        waits for the others and for the recorder)."""
        # the nodes stop by themselves when this process is gone (hil.rig.node.RigNode)
        # and accept on their inputs only what the rig's own nodes sent: a key for this run,
        # in their environment only (hil.transport.auth)
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", **{SUPERVISOR_ENV: str(os.getpid()),
                                                             AUTH_ENV: self.run_key})
        self.scen_file = scen_file
        for name in NODE_ORDER:
            self._start_node(name, scen_file)
        for name in self._may_restart():
            self._start_standby(name)

    def _start_view(self, scen_file: Path) -> None:
        """``hil view`` on ``view_port`` beside the nodes (an observer: not supervised, ended
        after them). It gets the run key (it tells the rig's messages from foreign ones, as the
        recorder does) and, in the secure profile, ``$HIL_ZENOH_CREDENTIALS`` or else the
        profile's tuner credentials."""
        if self.view_port is None:
            return
        argv = [sys.executable, "-m", "hil.cli", "view", str(scen_file), "--port",
                str(self.view_port), "--run-dir", str(self.run_dir)]
        if self.view_max_rate is not None:
            argv += ["--max-rate", repr(float(self.view_max_rate))]
        if self.rig.secure and not os.environ.get("HIL_ZENOH_CREDENTIALS"):
            from hil.transport.secure import load_profile

            tuner = Path(self.rig.secure) / f"{load_profile(self.rig.secure)['tuner']}.credentials"
            argv += ["--credentials", str(tuner)]
        log = open(self.run_dir / "view.log", "wb")
        try:
            self.view = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                         env=self.env, start_new_session=True)
        finally:
            log.close()

    def _may_restart(self) -> list[str]:
        """The nodes this run may start again: [rig.restart] on-failure, or a restart fault."""
        faulted = {f.node for f in getattr(self.scn, "faults", ()) if f.kind == "restart"}
        return [n for n in NODE_ORDER if n != "plant" and (
            self.rig.restart_of(n).policy == "on-failure" or n in faulted)]

    def _node_argv(self, name: str, scen_file: Path, wait_recorder: bool) -> list[str]:
        # the plant's first step, and a restarted node's first message, wait for the
        # recorder's link to it: what a node sends before is not recorded
        return [sys.executable, "-m", "hil.cli", "node", name, str(scen_file),
                "--run-dir", str(self.run_dir)] + (["--wait-recorder"] if wait_recorder else [])

    def _start_standby(self, name: str) -> None:
        """A process for the next restart of ``name``, its imports done (a second of CPU
        here, two with the other core busy), waiting for "go" on its stdin (``hil node
        --standby``): a restart then costs the node's session set-up, not a cold start.
        It writes to the node's log only once it runs."""
        if self.finished.is_set():
            return
        log = open(self.run_dir / f"{name}.log", "ab")
        try:
            self.standby[name] = subprocess.Popen(
                self._node_argv(name, self.scen_file, True) + ["--standby"],
                stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, env=self.env,
                start_new_session=True)
        finally:
            log.close()

    def _take_standby(self, name: str) -> subprocess.Popen | None:
        """The standby of ``name``, told to run (None: there is none, or it died)."""
        p = self.standby.pop(name, None)
        if p is None:
            return None
        try:
            assert p.stdin is not None
            p.stdin.write(b"go\n")
            p.stdin.close()
        except (OSError, ValueError):
            _terminate([p])
            _reap([p], STOP_GRACE)
            return None
        if p.poll() is not None:
            return None
        return p

    def _start_node(self, name: str, scen_file: Path, append_log: bool = False) -> bool:
        """Start ``name`` (``append_log``: again, after a failure or a restart fault) — from
        its standby if it has one ready. Returns whether it had."""
        p = self._take_standby(name) if append_log else None
        if p is not None:
            self.procs[name] = p
            # the next one once this one has had its start (its imports would slow it)
            self.standby_due[name] = time.monotonic() + RESTART_STARTUP
        else:
            log = open(self.run_dir / f"{name}.log", "ab" if append_log else "wb")
            self.procs[name] = subprocess.Popen(
                self._node_argv(name, scen_file, name == "plant" or append_log),
                stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True)
            log.close()
            if append_log and name in self._may_restart():
                self.standby_due[name] = time.monotonic() + RESTART_STARTUP
        self.reports[name].pid = self.procs[name].pid
        self.reports[name].t_start = time.monotonic()
        if len(self.procs) == len(NODE_ORDER):  # all four (at the start, and on a restart)
            tmp = self.run_dir / "pids.json.tmp"
            tmp.write_text(json.dumps({n: p.pid for n, p in self.procs.items()}))
            os.replace(tmp, self.run_dir / "pids.json")  # readers never see half of it
        return p is not None

    def _supervise(self, stop: threading.Event) -> None:
        """Until the end of the scenario, a signal, a start-up timeout or ``failure_grace`` after
        the first failure: exits, hangs, progress."""
        reports, procs, col = self.reports, self.procs, self.col
        last_line = 0.0
        t_first_failure = None
        started = False
        while not stop.is_set():
            now = time.monotonic()
            self._poll_exits()
            with self.lock:
                seen, kseen = dict(col.last_seen), dict(col.last_k)
                if col.started:
                    started = True
                done = col.clock_stop
            if started and not done:
                self._check_hangs(now, seen, kseen)
                self._restart_failed(now)
                for name, due in list(self.standby_due.items()):
                    if now >= due:
                        del self.standby_due[name]
                        with self.lock:
                            self._start_standby(name)
            if reports["plant"].returncode == 0 or done:
                if reports["plant"].returncode is None:
                    try:
                        procs["plant"].wait(timeout=5.0)
                        reports["plant"].returncode = procs["plant"].returncode
                    except subprocess.TimeoutExpired:
                        pass
                return
            if not started and now - self.t_launch > self.start_timeout:
                for r in reports.values():
                    if not r.failed and not self.lively.get(r.name):
                        self._fail(r, "did not start")
                return
            if any(r.failed and not self._restartable(r) for r in reports.values()):
                if t_first_failure is None:
                    t_first_failure = now
                elif now - t_first_failure > self.failure_grace:
                    return
            if self.progress and now - last_line > 0.5:
                last_line = now
                _progress(col, self.lock, now - self.t_launch, reports)
            stop.wait(0.05)

    def _restartable(self, r: NodeReport) -> bool:
        pol = self.rig.restart_of(r.name)
        return pol.policy == "on-failure" and r.restarts < pol.limit

    def _restart_failed(self, now: float) -> None:
        """[rig.restart]: a failed node with restarts left is ended (a hung one still runs)
        and started again after its back-off; its failure becomes a restart in the summary."""
        for r in self.reports.values():
            if not r.failed or not self._restartable(r):
                continue
            p = self.procs[r.name]
            if r.restart_at is None:
                pol = self.rig.restart_of(r.name)
                if now - r.t_start >= BACKOFF_RESET_S:  # it ran well before it failed
                    r.streak = 0
                r.restart_at = now + pol.backoff * 2 ** r.streak
                if p.poll() is None:  # hung: it goes before its successor comes
                    p.send_signal(signal.SIGCONT)
                    p.kill()
            if now < r.restart_at or p.poll() is None:
                continue
            why, t_failed = r.failed, r.t_failed
            r.restarts += 1
            r.streak += 1
            r.failed, r.t_failed, r.t_failed_unix, r.returncode, r.restart_at = \
                "", None, None, None, None
            self._respawn(r, why, t_failed, now)

    def _respawn(self, r: NodeReport, why: str, t_failed_s: float | None, now: float,
                 **extra: Any) -> None:
        """Start ``r``'s node again (its log appended to), list the restart in the summary
        (``n``: this node's how-many-th) and give it RESTART_STARTUP to speak before its
        silence is a hang."""
        n = 1 + sum(1 for x in self.restarts if x["node"] == r.name)
        self.restarts.append({"node": r.name, "n": n, "why": why, "t_failed_s": t_failed_s,
                              "t_restart_s": now - self.t_launch,
                              "t_restart_unix": time.time(), "old_pid": r.pid, **extra})
        self.hang_grace[r.name] = now + RESTART_STARTUP  # its silence so far: no hang
        standby = self._start_node(r.name, self.scen_file, append_log=True)
        self.restarts[-1].update(pid=r.pid, standby=standby)

    def restart_node(self, name: str, why: str) -> None:
        """Stop ``name`` as at the end of a run (SIGTERM; the driver ramps to neutral first)
        and start it again at once: a ``restart`` fault (hil/rig/faults.py), not a failure.
        Runs on the fault's thread; a node that already failed, or a run that is ending, is
        left alone."""
        with self.lock:
            r, p = self.reports[name], self.procs.get(name)
            if p is None or r.failed or self.finished.is_set() or name in self.planned:
                return
            self.planned.add(name)
            self.hang_grace[name] = math.inf
        t_stop = time.monotonic()
        try:
            _terminate([p])
            _reap([p], self.stop_ramp + 1.0 if name == "driver" else STOP_GRACE)
            with self.lock:
                if self.finished.is_set():
                    return
                self._respawn(r, why, t_stop - self.t_launch, time.monotonic(),
                              returncode=p.returncode)
                r.returncode = None
        finally:
            with self.lock:
                self.planned.discard(name)
                self.hang_grace[name] = min(self.hang_grace.get(name, 0.0),
                                            time.monotonic() + RESTART_STARTUP)

    def _poll_exits(self) -> None:
        for name, p in list(self.procs.items()):
            if name in self.planned:
                continue
            rc = p.poll()
            r = self.reports[name]
            if rc is not None and r.returncode is None:
                r.returncode = rc
                if not (name == "plant" and rc == 0) and not self.finished.is_set() \
                        and not r.failed:
                    self._fail(r, f"killed by signal {-rc}" if rc < 0 else f"exited {rc}")

    def _check_hangs(self, now: float, seen: dict[str, float],
                     kseen: dict[str, int] | None = None) -> None:
        """A node hangs when its output topic is silent for HANG_PERIODS of its periods
        while its input still flows (HANG_RULES), counted from the first input it has not
        answered (not from its last output: its input may itself have paused). An input is
        answered by an output of its step (``kseen``: the highest k seen on each topic) — not
        by arrival order: two nodes' messages reach the launcher over two links, and a
        step's answer may land before the step's input."""
        kseen = kseen or {}
        for name, (out_t, in_t) in HANG_RULES.items():
            r = self.reports[name]
            last = seen.get(out_t)
            if last is None:
                continue
            silent = now - last
            fed = True
            if in_t is not None:
                t_in = seen.get(in_t)
                fed = t_in is not None and now - t_in < self._limit(in_t)
                k_in, k_out = kseen.get(in_t), kseen.get(out_t)
                if t_in is None or t_in <= last or (
                        k_in is not None and k_out is not None and k_out >= k_in):
                    self.unanswered.pop(name, None)  # every input so far answered
                else:  # silent since the first input it has not answered (its input too
                    # may have been silent before, waiting on a neighbour: a restart)
                    since = self.unanswered.get(name)
                    if since is None or since <= last:
                        since = self.unanswered[name] = t_in
                    silent = min(silent, now - since)
            if silent > self._limit(out_t) and fed \
                    and not r.failed and self.procs[name].poll() is None \
                    and now >= self.hang_grace.get(name, 0.0):  # a restarted node: a hang
                self._fail(r, "hung")


def _record_can(rig: Any, rec: McapRecorder, stop: threading.Event) -> None:
    from hil.transport.can.bus import open_bus
    from hil.transport.can.config import BusConfig

    try:
        bus = open_bus(BusConfig.from_dict({**rig.can, "pace": False}))
    except Exception:
        return
    with bus:
        while not stop.is_set():
            f = bus.recv(0.1)
            if f is not None:
                rec.write_can(f.arbitration_id, f.data, time.time_ns(), f.is_extended_id)


def _terminate(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGCONT)  # a SIGSTOPped node must run to handle SIGTERM
                p.terminate()
            except ProcessLookupError:
                pass


def _reap(procs: list[subprocess.Popen], grace: float) -> None:
    end = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            # not stopped in time: every thread's stack into its log first (the node's
            # faulthandler, hil.rig.node), then SIGKILL
            try:
                p.send_signal(signal.SIGUSR1)
                p.wait(timeout=DUMP_WAIT)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
            p.kill()
            p.wait(timeout=5.0)


def _stop_all(procs: dict[str, subprocess.Popen], driver_grace: float = STOP_GRACE) -> None:
    """SIGTERM what we started (by PID), then SIGKILL after a grace period. The driver goes
    with the upstream nodes and is given ``driver_grace`` to ramp to neutral; the devices
    stop last, so they follow that ramp (and are not left to their watchdog)."""
    first = [procs[n] for n in ("plant", "controller", "driver") if n in procs]
    _terminate(first)
    _reap(first, max(STOP_GRACE, driver_grace))
    rest = [p for n, p in procs.items() if n not in ("plant", "controller", "driver")]
    _terminate(rest)
    _reap(rest, STOP_GRACE)


def _progress(col: Collector, lock: threading.Lock, wall: float,
              reports: dict[str, NodeReport]) -> None:
    with lock:
        t = col.last_t
        ex, ey, ez = col.last_err
    rtf = t / wall if wall > 0 else 0.0
    bad = ", ".join(f"{r.name} {r.failed}" for r in reports.values() if r.failed)
    sys.stderr.write(f"\rt = {t:7.1f} s  {rtf:6.1f}x real time  error along {ex:+.3f} lateral "
                     f"{ey:+.3f} vertical {ez:+.3f} m  {bad}   ")
    sys.stderr.flush()
