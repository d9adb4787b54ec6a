"""The lifecycle every rig process shares, written once.

A node is a :class:`RigNode` subclass that holds its own state in attributes and defines its
step and input handlers; the base owns the rest (after ROS 2's managed nodes):

``configure``  the node's cores and buses, before any session opens (a bad config fails here);
``activate``   the Zenoh participant is open, the parameter service answers: subscribe, wait for
               the peers; a non-None return ends the run with that exit code;
``spin_once``  one pass of the main loop (it waits for its own events, briefly); False ends it;
``deactivate`` the loop has ended (scenario over, ``--duration``, SIGTERM/SIGINT, an error):
               stop the node's threads;
``cleanup``    after the final diagnostics and the session's close: buses, files.

Between them the base runs the Zenoh participant (liveliness token, decoded subscriptions),
the parameter server and the scenario's scheduled sets, the 1 s diagnostics, the duration
limit and the stop signals, and writes the final counters to ``<run_dir>/<node>-diag.json``
— on every way out, a failure included (``try``/``finally``).
"""

from __future__ import annotations

import abc
import faulthandler
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

from hil.params.declarations import ParamTable
from hil.params.service import ParamServer, ScheduledSets
from hil.results.rundir import final_diag_path
from hil.runtime import RigClock, install_stop_handlers
from hil.transport.auth import key_from_env
from hil.transport.messages import json_safe
from hil.transport.participant import Participant

__all__ = ["RigNode", "DIAG_PERIOD", "SUPERVISOR_ENV", "SUPERVISOR_POLL", "RECORDER",
           "START_TIMEOUT"]

DIAG_PERIOD = 1.0  # s of wall time between two diag messages
SUPERVISOR_ENV = "HIL_SUPERVISOR_PID"  # set by hil launch for the nodes it starts
SUPERVISOR_POLL = 0.1  # s between two looks at the supervisor
RECORDER = "recorder"  # the launcher's liveliness name once it is linked to every node
START_TIMEOUT = 20.0  # s a node waits for its peers (or the recorder) before it gives up


class RigNode(abc.ABC):
    """One rig process. Subclasses set ``name`` and define the hooks; :meth:`run` is the
    process (``hil node NAME``)."""

    name: ClassVar[str]
    diag_period: ClassVar[float | None] = DIAG_PERIOD  # None: the node publishes its own

    def __init__(self, scn: Any, run_dir: Path | None = None, duration: float | None = None,
                 wait_recorder: bool = False):
        """``wait_recorder``: publish nothing before the launcher's recorder is linked to
        this process (its ``recorder`` liveliness token: peer links are direct, and what a
        node sends before its link to the launcher is up reaches the other nodes unrecorded
        — the plant at the start, a node the launcher restarted)."""
        self.scn = scn
        self.wait_recorder = wait_recorder
        self.start_timeout = START_TIMEOUT  # s for the recorder (a node may set its own)
        self.rig = scn.rig
        self.run_dir = Path(run_dir) if run_dir else None
        self.duration = duration  # s of wall time, None: until the scenario's end or a signal
        self.lockstep = self.rig.clock == "lockstep"
        self.period = scn.controller.period  # s, the control step L
        self.clock = RigClock(self.rig.time_scale)
        self.schedule = ScheduledSets(scn, self.name)
        self.node: Participant  # set by run(), while the session is open
        self.params: ParamServer
        # started by a supervisor (hil launch): stop when it is gone, whatever killed it
        self.supervisor_pid = int(os.environ.get(SUPERVISOR_ENV, "0") or 0)
        self.supervisor_lost = False
        self._diag_sent: dict[str, Any] | None = None  # the last diag published

    # -- the hooks ----------------------------------------------------------------------
    def configure(self) -> None:
        """Before the session opens (cores, buses)."""

    @abc.abstractmethod
    def param_table(self) -> ParamTable:
        """The node's live parameters (``hil.params.declarations``)."""

    @property
    @abc.abstractmethod
    def param_lock(self) -> Any:
        """The node's step lock: a parameter set lands between two steps."""

    @abc.abstractmethod
    def param_where(self) -> tuple[int, float]:
        """(k, t) of the first step a parameter set made now acts on (called under the lock)."""

    def activate(self) -> int | None:
        """Subscribe and wait for peers; a return value ends the run with that exit code."""
        return None

    @abc.abstractmethod
    def spin_once(self) -> bool:
        """One pass of the main loop; False when the node's run is complete."""

    def deactivate(self) -> None:
        """The loop has ended: stop the node's own threads (the session is still open)."""

    def update_diag(self) -> None:
        """Put the node's counters and stats into ``self.node`` before a diag message."""

    def diag_time(self) -> float:
        """The ``t`` of a diag message (the node's clock)."""
        return self.clock.now()

    def cleanup(self) -> None:
        """After the session closed (also after a failure): close buses and files."""

    # -- helpers for the nodes ------------------------------------------------------------
    def apply_scheduled(self, t: float) -> None:
        """The scenario's ``[[schedule]]`` changes due by ``t``, through the parameter server
        (the same path as a live set)."""
        for changes in self.schedule.due(t):
            self.params.apply(changes, "schedule", "schedule")

    def watch_link(self, bus: Any) -> None:
        """Report the CAN link of ``bus`` (a :class:`hil.transport.can.bus.CanBus`) going down
        and coming back: on ``<node>/bus`` (recorded, summarized) and a line in the log; the
        bus reopens itself meanwhile."""
        bus.on_link = self._on_link

    def _on_link(self, ev: dict[str, Any]) -> None:
        _, t = self.param_where()
        msg = {"t": float(t), "state": ev["state"], "reason": str(ev.get("reason", "")),
               "down_s": float(ev.get("down_s", 0.0)), "interface": ev["interface"],
               "channel": ev["channel"], "t_unix": time.time()}
        try:
            self.node.publish("bus", msg)
        except Exception:  # a closing session: the log line still says it
            pass
        what = (f"down ({msg['reason']}): its watchdogs take over, the bus reopens itself"
                if msg["state"] == "down" else f"back up after {msg['down_s']:.2f} s")
        sys.stderr.write(f"{self.name}: CAN link {msg['interface']} {msg['channel']} "
                         f"{what}\n")
        sys.stderr.flush()

    def final_extra(self) -> dict[str, Any]:
        """What the node's final diag file holds besides its diag message (series too long
        for a message every second)."""
        return {}

    def publish_diag(self, final: bool = False) -> None:
        """Counters and stats on ``<node>/diag``; ``final`` also writes them to
        ``<run_dir>/<node>-diag.json`` first (a put just before the session closes may never
        leave, and a lockstep lap can be shorter than the diag period)."""
        self.update_diag()
        msg = self.node.diag_message(self.diag_time())
        if final and self.run_dir is not None:
            try:
                final_diag_path(self.run_dir, self.name).write_text(
                    json.dumps(json_safe({**msg, **self.final_extra()}), indent=1) + "\n")
            except OSError:  # a full disk must not fail the node's shutdown
                msg["counters"]["diag.write_errors"] = 1.0
        if msg == self._diag_sent:
            return  # nothing new (the final one of a node idle since): the same bytes again
            # would carry the same MAC, and every subscriber would refuse them as a replay
        self._diag_sent = msg
        self.node.publish("diag", msg)

    # -- the lifecycle ----------------------------------------------------------------------
    def run(self) -> int:
        """The process: configure, activate, spin until done, deactivate, final diag, close."""
        # SIGUSR1 writes every thread's stack to stderr (the node's log), from the C signal
        # handler: it works where a Python handler cannot run (a thread stuck in a native
        # call); the launcher sends it to a node that did not stop in time, before SIGKILL
        if hasattr(signal, "SIGUSR1") and threading.current_thread() is threading.main_thread():
            faulthandler.register(signal.SIGUSR1, all_threads=True)
        try:
            self.configure()
            with Participant(self.name, self.rig, auth_key=key_from_env()) as node:
                self.node = node
                install_stop_handlers(node.stop)
                self.params = ParamServer(node, self.param_table(), self.param_lock,
                                          self.param_where)
                try:
                    return self._spin()
                finally:
                    node.stop.set()
                    try:
                        self.deactivate()
                    finally:
                        try:
                            self.publish_diag(final=True)
                        except Exception:  # a broken session must not hide the first error
                            pass
                        self.params.close()
        finally:
            self.cleanup()

    def _watch_supervisor(self) -> None:
        """A thread: the supervisor's death (our parent changes) stops the node like SIGTERM,
        within SUPERVISOR_POLL (the nodes run in their own sessions: nothing else tells)."""
        stop = self.node.stop
        while not stop.wait(SUPERVISOR_POLL):
            if os.getppid() != self.supervisor_pid:
                self.supervisor_lost = True
                self.node.count("supervisor_lost")
                self.node.state = "supervisor_lost"
                stop.set()

    def _await_recorder(self) -> bool:
        end = time.monotonic() + self.start_timeout
        while not self.node.stop.is_set() and time.monotonic() < end:
            if RECORDER in self.node.alive_nodes(1.0):
                return True
            self.node.stop.wait(0.05)
        return False

    def _spin(self) -> int:
        node = self.node
        if self.supervisor_pid:
            threading.Thread(target=self._watch_supervisor, name=f"{self.name}-supervisor",
                             daemon=True).start()
        if self.wait_recorder and not self._await_recorder():
            node.count("recorder_not_seen")
            node.state = "fault"
            return 3
        rc = self.activate()
        if rc is not None:
            node.state = "fault"
            return rc
        if node.state == "init":
            node.state = "active"
        t_end = None if self.duration is None else time.monotonic() + self.duration
        next_diag = time.monotonic()
        while not node.stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if not self.spin_once():
                break
            if self.diag_period is not None and time.monotonic() >= next_diag:
                self.publish_diag()
                next_diag = time.monotonic() + self.diag_period
        return 0


