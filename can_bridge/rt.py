"""Real-time hygiene and overload accounting shared by the bridge and the controller.

Realtime mode only (lockstep never calls :func:`realtime_section`):

- **SCHED_FIFO** at the asked priority when the process may (root or
  ``CAP_SYS_NICE``; refused inside a user namespace), else one warning line;
- **mlockall** (``MCL_CURRENT | MCL_FUTURE``), so no page fault lands inside a
  period; refused: one warning line;
- **CPU affinity**: one core per node where two or more are allowed (the bridge
  on the first allowed core, the controller on the second);
- **timer slack** of 1 ns (``PR_SET_TIMERSLACK``), so a sleep ends when asked;
- **companion threads** (the node's trace writer thread): when the node took SCHED_FIFO,
  SCHED_FIFO one priority below it. Such a thread takes the GIL; under the default
  scheduler it could be preempted while holding it (by the other node's loop, or anything
  else on its core) and leave the node's loop waiting for the GIL for as long: a
  priority inversion, measured as most of the 1 kHz deadline misses. As a real-time
  thread it is never preempted by ordinary tasks, and when the other node's loop takes its
  core the kernel moves it to a core that is free (it is not pinned: under overload, when
  its own node's loop takes all of its core, it still writes on the other one);
- **the GIL's switch interval** lowered to :data:`SWITCH_INTERVAL_S` (from CPython's
  5 ms), so a companion holding the GIL hands it over within that when the loop asks;
- **gc**: collected, frozen and disabled after set-up, enabled again at teardown.

Everything is undone on exit, so the embedded mode (both nodes as threads of one
process) leaves the process as it found it: process-wide settings (mlockall, gc)
are reference-counted over the sections open in the process.

Time is an integer tick: :func:`tick_ns` gives ``round(k * dt)`` in integer
nanoseconds for every ``k`` (never a sum of steps), and :func:`sleep_until`
sleeps to an absolute monotonic deadline, spinning only the last
:data:`SPIN_NS`.

The module also holds two small counters both nodes use under overload:
:class:`CycleCost` (the work of each cycle, frame-in to frame-out) and
:class:`UnknownFrames` (a flood of unknown identifiers counted per identifier,
with at most one summary event per identifier per second).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import gc
import logging
import math
import os
import resource
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

#: :func:`sleep_until` busy-waits only this last part of a wait, ns.
SPIN_NS = 50_000
#: ``mlockall`` flags (``<sys/mman.h>``).
MCL_CURRENT, MCL_FUTURE = 1, 2
#: ``prctl`` option for the calling thread's timer slack (``<linux/prctl.h>``).
PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30
#: ``sys.setswitchinterval`` inside a realtime section, s (CPython's default is 5 ms).
SWITCH_INTERVAL_S = 100e-6
#: The core index (among the allowed cores) each node is pinned to.
CPU_INDEX = {"bridge": 0, "controller": 1}
#: At most one ``unknown_frames`` event per identifier per this much trace time, ns.
UNKNOWN_EVENT_EVERY_NS = 1_000_000_000
#: The SCHED_FIFO priority the command lines ask for in realtime mode unless told otherwise
#: (cyclictest's ``-p 80`` too); ``--rt-priority 0`` keeps the default scheduler.
DEFAULT_RT_PRIORITY = 80


def _rt_priority(text: str) -> int | None:
    value = int(text)
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value} is not a priority from 0 to 99")
    return value or None


def add_rt_priority_argument(parser: argparse.ArgumentParser, who: str) -> None:
    """``--rt-priority N`` for a command line: SCHED_FIFO at ``N`` in realtime mode, by
    default :data:`DEFAULT_RT_PRIORITY`; ``0`` gives ``None`` (the default scheduler).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The parser to add the option to.
    who : str
        What runs under it, for the help text ("both nodes", "the bridge", ...).
    """
    parser.add_argument(
        "--rt-priority",
        type=_rt_priority,
        default=DEFAULT_RT_PRIORITY,
        metavar="N",
        help=f"realtime: run {who} under SCHED_FIFO priority N when permitted, with one "
        f"warning line when not (default {DEFAULT_RT_PRIORITY}; 0: the default scheduler)",
    )


def tick_ns(tick: int, dt_s: float) -> int:
    """Time of ``tick`` in integer nanoseconds: ``round(tick * dt)``, exact for
    every tick (never a sum of rounded steps)."""
    return round(tick * dt_s * 1e9)


def tick_at(elapsed_ns: int, dt_s: float) -> int:
    """The newest tick ``k`` whose time :func:`tick_ns` is at or before ``elapsed_ns``."""
    k = max(0, math.floor(elapsed_ns / (dt_s * 1e9)))
    while tick_ns(k + 1, dt_s) <= elapsed_ns:
        k += 1
    while k > 0 and tick_ns(k, dt_s) > elapsed_ns:
        k -= 1
    return k


def sleep_until(deadline_ns: int) -> None:
    """Sleep to the absolute ``time.monotonic_ns()`` deadline; spin the last :data:`SPIN_NS`."""
    while True:
        remaining = deadline_ns - time.monotonic_ns()
        if remaining <= 0:
            return
        if remaining > SPIN_NS:
            time.sleep((remaining - SPIN_NS) / 1e9)


# ---- the realtime section ------------------------------------------------------------


@dataclass
class RtReport:
    """What a realtime section obtained."""

    sched_fifo: bool = False
    mlockall: bool = False
    cpu: int | None = None
    gc_frozen: bool = False
    companions: int = 0  # threads serving the node taken under SCHED_FIFO just below it

    def as_dict(self) -> dict[str, object]:
        """The report as plain data (for the node summaries)."""
        return {
            "sched_fifo": self.sched_fifo,
            "mlockall": self.mlockall,
            "cpu": self.cpu,
            "gc_frozen": self.gc_frozen,
            "companions": self.companions,
        }


_lock = threading.Lock()
_open = {"mlock": 0, "gc": 0, "sections": 0, "switch": 0}
_switch_was = [0.005]
_gc_was_enabled = [True]
#: The cores the process may use, taken when its first section opens: a thread
#: started inside a pinned one inherits one core, yet its node gets its own.
_allowed: list[set[int]] = []


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _mlockall() -> bool:
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        log.warning("mlockall: no libc here; memory stays pageable")
        return False
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        log.warning(
            "mlockall refused (%s): memory stays pageable (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK)",
            os.strerror(err),
        )
        return False
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and _locked_bytes() <= soft:
        # Locked within the limit: no CAP_IPC_LOCK, so with MCL_FUTURE an allocation
        # that grows past RLIMIT_MEMLOCK would fail. Keep what is mapped now locked.
        libc.munlockall()
        if libc.mlockall(MCL_CURRENT) != 0:
            log.warning("mlockall(MCL_CURRENT) refused: memory stays pageable")
            return False
        log.warning(
            "mlockall: current memory locked, future allocations not "
            "(RLIMIT_MEMLOCK %d bytes and no CAP_IPC_LOCK)",
            soft,
        )
    return True


def _locked_bytes() -> int:
    """This process's locked memory (``VmLck``), bytes; 0 when unknown."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmLck:"):
                return int(line.split()[1]) * 1024
    return 0


def _munlockall() -> None:
    libc = _libc()
    if libc is not None and hasattr(libc, "munlockall"):
        libc.munlockall()


def _set_timerslack(ns: int) -> int | None:
    """Set the calling thread's timer slack; returns the previous one (None: not Linux)."""
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        return None
    previous = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    if previous < 0 or libc.prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        return None
    return int(previous)


def try_sched_fifo(priority: int | None) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread, when asked and permitted.

    Returns whether it took; a refusal is one warning line (the loop then runs
    under the default scheduler).
    """
    if priority is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning(
            "SCHED_FIFO priority %d not permitted (%s): keeping the default scheduler "
            "(needs root or CAP_SYS_NICE, and no user namespace)",
            priority,
            exc.strerror or exc,
        )
        return False
    return True


def _pin(role: str, allowed_set: set[int]) -> tuple[int | None, set[int] | None]:
    """Pin the calling thread to its node's core among ``allowed_set``; returns
    (core, the thread's previous set)."""
    if not hasattr(os, "sched_setaffinity"):
        return None, None
    allowed = sorted(allowed_set)
    if len(allowed) < 2 or role not in CPU_INDEX:
        return None, None
    previous = os.sched_getaffinity(0)
    core = allowed[CPU_INDEX[role] % len(allowed)]
    try:
        os.sched_setaffinity(0, {core})
    except OSError as exc:
        log.warning("CPU affinity to core %d refused (%s)", core, exc.strerror or exc)
        return None, None
    return core, previous


def _companions_join(threads: list[int], priority: int) -> list[tuple[int, int, os.sched_param]]:
    """SCHED_FIFO at ``priority`` for each thread (native id); returns each thread taken
    with the scheduler to restore."""
    taken = []
    for tid in threads:
        try:
            previous = (os.sched_getscheduler(tid), os.sched_getparam(tid))
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:  # the thread ended, or a refusal: it runs as it was
            log.debug("companion thread %d: %s", tid, exc.strerror or exc)
            continue
        taken.append((tid, *previous))
    return taken


def _companions_leave(taken: list[tuple[int, int, os.sched_param]]) -> None:
    for tid, policy, param in taken:
        with contextlib.suppress(OSError):  # a thread may have ended since
            os.sched_setscheduler(tid, policy, param)


@contextlib.contextmanager
def realtime_section(
    role: str, priority: int | None = None, companions: Iterable[int | None] = ()
) -> Iterator[RtReport]:
    """Run the calling thread's loop with real-time hygiene; undo all of it on exit.

    Parameters
    ----------
    role
        ``"bridge"`` or ``"controller"``: picks the core (see :data:`CPU_INDEX`).
    priority
        SCHED_FIFO priority (1..99) to ask for; ``None`` keeps the default scheduler.
    companions
        Native ids (``threading.Thread.native_id``) of the threads that serve this loop
        and take the GIL (its trace writer thread); ``None`` entries are skipped. When
        SCHED_FIFO took, each runs under SCHED_FIFO at ``priority - 1``.

    Yields
    ------
    RtReport
        What was obtained.
    """
    report = RtReport()
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    param = os.sched_getparam(0) if hasattr(os, "sched_getparam") else None
    with _lock:
        if _open["sections"] == 0:
            _allowed[:] = [os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()]
        _open["sections"] += 1
        allowed = set(_allowed[0])
        if _open["mlock"] == 0:
            report.mlockall = _mlockall()
            if report.mlockall:
                _open["mlock"] = 1
        else:
            _open["mlock"] += 1
            report.mlockall = True
    report.cpu, previous_cpus = _pin(role, allowed)
    previous_slack = _set_timerslack(1)
    report.sched_fifo = try_sched_fifo(priority)
    threads = [tid for tid in companions if tid is not None]
    taken = []
    if report.sched_fifo and priority is not None and threads:
        taken = _companions_join(threads, max(1, priority - 1))
    report.companions = len(taken)
    with _lock:  # process-wide, as gc: set by the first section open, restored by the last
        if _open["switch"] == 0:
            _switch_was[0] = sys.getswitchinterval()
            sys.setswitchinterval(min(_switch_was[0], SWITCH_INTERVAL_S))
        _open["switch"] += 1
    with _lock:  # after set-up: what exists now lives to the end of the run
        if _open["gc"] == 0:
            _gc_was_enabled[0] = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
        _open["gc"] += 1
        report.gc_frozen = True
    try:
        yield report
    finally:
        _companions_leave(taken)
        with _lock:
            _open["sections"] -= 1
            _open["switch"] -= 1
            if _open["switch"] == 0:
                sys.setswitchinterval(_switch_was[0])
            _open["gc"] -= 1
            if _open["gc"] == 0:
                gc.unfreeze()
                if _gc_was_enabled[0]:
                    gc.enable()
            if report.mlockall:
                _open["mlock"] -= 1
                if _open["mlock"] == 0:
                    _munlockall()
        if report.sched_fifo and policy is not None and param is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, policy, param)
        if previous_slack is not None:
            _set_timerslack(previous_slack)
        if previous_cpus is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, previous_cpus)


# ---- what this machine permits --------------------------------------------------------


@dataclass
class Capabilities:
    """What ``hilcan rt check`` found (each tried, then undone)."""

    cores: int
    allowed_cores: list[int]
    sched_fifo: bool
    sched_fifo_detail: str
    fifo_max_priority: int | None
    mlockall: bool
    mlockall_detail: str
    affinity: bool
    rt_runtime_us: int | None
    preempt: str
    cyclictest: str | None
    problems: list[str] = field(default_factory=list)


def capabilities() -> Capabilities:
    """Try each real-time setting on the calling thread and undo it at once."""
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    fifo, fifo_detail, fifo_max = False, "not Linux", None
    if hasattr(os, "sched_setscheduler"):
        fifo_max = os.sched_get_priority_max(os.SCHED_FIFO)
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            fifo, fifo_detail = True, "permitted"
            os.sched_setscheduler(0, policy, param)
        except OSError as exc:
            fifo_detail = f"refused ({exc.strerror or exc}): needs root or CAP_SYS_NICE"
    locked, lock_detail = False, "no libc"
    libc = _libc()
    if libc is not None and hasattr(libc, "mlockall"):
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            locked, lock_detail = True, "permitted"
            libc.munlockall()
        else:
            lock_detail = f"refused ({os.strerror(ctypes.get_errno())})"
    affinity = False
    if len(allowed) >= 1 and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {allowed[0]})
            os.sched_setaffinity(0, set(allowed))
            affinity = True
        except OSError:
            affinity = False
    runtime = None
    with contextlib.suppress(OSError, ValueError):
        runtime = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text().strip())
    version = os.uname().version
    preempt = (
        "PREEMPT_RT"
        if "PREEMPT_RT" in version
        else "PREEMPT"
        if "PREEMPT" in version
        else "no preemption model in uname"
    )
    caps = Capabilities(
        cores=os.cpu_count() or 1,
        allowed_cores=allowed,
        sched_fifo=fifo,
        sched_fifo_detail=fifo_detail,
        fifo_max_priority=fifo_max,
        mlockall=locked,
        mlockall_detail=lock_detail,
        affinity=affinity,
        rt_runtime_us=runtime,
        preempt=preempt,
        cyclictest=shutil.which("cyclictest"),
    )
    if not fifo:
        caps.problems.append("SCHED_FIFO refused: realtime runs under the default scheduler")
    if not locked:
        caps.problems.append("mlockall refused: page faults may land inside a period")
    if len(allowed) < 2:
        caps.problems.append("fewer than two cores allowed: the nodes share one")
    return caps


# ---- overload accounting --------------------------------------------------------------


class CycleCost:
    """The work of each cycle (frame-in to frame-out), in integer ns."""

    def __init__(self) -> None:
        self.samples_ns: list[int] = []

    def add(self, ns: int) -> None:
        """One cycle's work, ns."""
        self.samples_ns.append(ns)

    def quantile_s(self, q: float) -> float:
        """The ``q`` quantile of the cycle cost, s (NaN before any cycle)."""
        if not self.samples_ns:
            return math.nan
        s = sorted(self.samples_ns)
        return s[min(len(s) - 1, round(q * (len(s) - 1)))] / 1e9


class UnknownFrames:
    """A flood of frames with identifiers the protocol does not know, counted.

    Each identifier's first frame gives one ``unknown_frames`` event at once;
    later frames are counted, and the next event for that identifier (with the
    count since the last one) comes no sooner than :data:`UNKNOWN_EVENT_EVERY_NS`
    of trace time later. :meth:`flush` writes what is left at the end of a run.

    Parameters
    ----------
    emit
        ``emit(t_ns, detail)`` writes one event (e.g. a trace's ``event``
        with the kind bound); ``None`` only counts.
    """

    def __init__(self, emit: Callable[[int, dict[str, object]], None] | None) -> None:
        self.emit = emit
        self.total: dict[int, int] = {}
        self._since: dict[int, int] = {}
        self._last_ns: dict[int, int] = {}

    def count(self, arb_id: int, t_ns: int) -> None:
        """Count one unknown frame of ``arb_id`` seen at trace time ``t_ns``."""
        self.total[arb_id] = self.total.get(arb_id, 0) + 1
        self._since[arb_id] = self._since.get(arb_id, 0) + 1
        last = self._last_ns.get(arb_id)
        if last is None or t_ns - last >= UNKNOWN_EVENT_EVERY_NS:
            self._emit(arb_id, t_ns)

    def flush(self, t_ns: int) -> None:
        """Write one event per identifier with frames not yet reported."""
        for arb_id in [a for a, n in self._since.items() if n]:
            self._emit(arb_id, t_ns)

    def _emit(self, arb_id: int, t_ns: int) -> None:
        n = self._since.get(arb_id, 0)
        self._since[arb_id] = 0
        self._last_ns[arb_id] = t_ns
        if self.emit is not None and n:
            self.emit(
                t_ns,
                {"id": f"{arb_id:08X}", "frames": n, "total": self.total[arb_id]},
            )
