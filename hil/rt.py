"""Real-time settings for the loop thread: CPU affinity, SCHED_FIFO, mlockall, gc.freeze.

Each is applied where permitted and reported either way (``RtReport``); none is silently
assumed. The loop's CPU is kept for the loop: every other thread of the process (Zenoh's
runtime) and the MCAP writer process are moved to the remaining CPUs. On this 2-core machine
that pinning took deadline misses of the 2-link demo from ~40 to ~0 in 3 s (measured).

SCHED_FIFO with a loop that spins the whole period would hit the kernel's RT throttling
(sched_rt_runtime_us, 95 % by default) and be stopped for 50 ms a second, so it is only for
configs that sleep (spin_us well below the period).

One loop a CPU: a loop that pins itself claims its CPU first, with an exclusive ``flock`` on
``<run dir>/cpu<N>.claim`` (the run dir: ``$HIL_RUN_DIR``, else ``/run/hil`` where it exists, which
the systemd units create), and a second loop on that CPU, in this process or another, is refused
naming the arm that has it. The kernel drops the lock with the process, so a crashed daemon leaves
no claim behind. Without a run dir (a development machine) nothing is claimed, and the report
says so.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import fcntl
import gc
import json
import os
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import StartupError

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RtReport:
    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"applied": self.applied, "refused": self.refused}


def loop_cpu(requested: int | None) -> int | None:
    """The CPU for the loop: ``requested``, or the last allowed CPU when there are two or more."""
    cpus = sorted(os.sched_getaffinity(0))
    if requested is not None:
        return requested
    return cpus[-1] if len(cpus) >= 2 else None


def other_cpus(cpu: int, allowed: set[int]) -> set[int]:
    rest = set(allowed) - {cpu}
    return rest or {cpu}


def pin_other_threads(rest: set[int], report: RtReport) -> None:
    """Move every thread of this process but the caller to the CPUs ``rest``."""
    me = threading.get_native_id()
    moved = 0
    for tid in os.listdir("/proc/self/task"):
        tid = int(tid)
        if tid == me:
            continue
        try:
            os.sched_setaffinity(tid, rest)
            moved += 1
        except OSError:
            pass
    report.applied.append(f"{moved} other thread(s) moved to CPUs {sorted(rest)}")


_qos_fd: int | None = None
_saved_policy: tuple | None = None  # (policy, sched_param) of the loop thread before apply()


def hold_cpu_latency(max_us: int, report: RtReport) -> None:
    """Ask the kernel (PM QoS, /dev/cpu_dma_latency) to keep CPUs out of idle states slower than
    ``max_us`` while the loop runs, as cyclictest does. On this VM's haltpoll idle driver it
    took the compute time of a cycle after a sleep from ~500 us back to ~280 us (measured)."""
    global _qos_fd
    if max_us < 0 or _qos_fd is not None:
        return
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, struct.pack("i", max_us))
        _qos_fd = fd
        report.applied.append(f"cpu_dma_latency {max_us} us")
    except OSError as exc:
        report.refused.append(f"cpu_dma_latency {max_us} us: {exc.strerror}")


RUN_DIR_ENV = "HIL_RUN_DIR"
DEFAULT_RUN_DIR = "/run/hil"  # the units' RuntimeDirectory=hil
_claims: dict[int, int] = {}  # CPU -> the open, locked claim file's descriptor


def run_dir() -> Path | None:
    """Where CPU claims live: ``$HIL_RUN_DIR``, else /run/hil if it exists, else None (no claims)."""
    given = os.environ.get(RUN_DIR_ENV)
    if given:
        return Path(given)
    return Path(DEFAULT_RUN_DIR) if os.path.isdir(DEFAULT_RUN_DIR) else None


def claim_cpu(cpu: int, owner: str, report: RtReport) -> None:
    """Claim ``cpu`` for the loop of arm ``owner`` until :func:`restore` (or this process ends);
    StartupError naming the arm that holds it already."""
    where = run_dir()
    if where is None:
        report.refused.append(f"CPU {cpu} claim: no ${RUN_DIR_ENV} and no {DEFAULT_RUN_DIR}, so another "
                              "loop could share this CPU unnoticed")
        return
    path = where / f"cpu{cpu}.claim"
    try:
        where.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise StartupError(f"cannot claim CPU {cpu} for the loop: {path}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
        except ValueError:
            holder = {}
        os.close(fd)
        who = (f"arm {holder['robot']!r} (pid {holder.get('pid', '?')}; {path})" if holder.get("robot")
               else f"another loop ({path})")
        free = [c for c in sorted(os.sched_getaffinity(0)) if c != cpu and not _held(where / f"cpu{c}.claim")]
        raise StartupError(f"CPU {cpu} already runs the loop of {who}; two loops on one CPU "
                           f"miss each other's deadlines: give arm {owner!r} another [loop] cpu_affinity"
                           + (f" (unclaimed: {', '.join(map(str, free))})" if free else "")) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps({"robot": owner, "pid": os.getpid()}).encode(), 0)
    _claims[cpu] = fd
    report.applied.append(f"CPU {cpu} claimed for arm {owner!r} ({path})")


def _held(path: Path) -> bool:
    """Whether a loop holds the claim ``path`` now (a file left by one that ended is not held)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def release_cpus() -> None:
    """Give up every CPU this process claimed."""
    while _claims:
        _cpu, fd = _claims.popitem()
        os.close(fd)  # (closing it drops the lock)


def apply(cpu: int | None, fifo_priority: int, lock_memory: bool, helpers: dict[str, int | None] | None,
          cpu_latency_us: int = -1, owner: str | None = None) -> RtReport:
    """Apply the settings to the calling thread (the loop); returns what took effect. The
    ``helpers`` ({what: pid or None}: the MCAP writer, the live view) are moved to the other
    CPUs with this process's other threads. With an ``owner`` (the arm's name), ``cpu`` is
    claimed first (:func:`claim_cpu`): refused, nothing else is applied."""
    global _saved_affinity, _saved_policy
    report = RtReport()
    if cpu is not None and owner is not None:
        claim_cpu(cpu, owner, report)
    hold_cpu_latency(cpu_latency_us, report)
    if cpu is not None:
        _saved_affinity = _affinities()
        rest = other_cpus(cpu, os.sched_getaffinity(0))
        try:
            os.sched_setaffinity(0, {cpu})
            report.applied.append(f"loop thread pinned to CPU {cpu}")
            pin_other_threads(rest, report)
            for what, pid in (helpers or {}).items():
                if pid is not None:
                    os.sched_setaffinity(pid, rest)
                    report.applied.append(f"{what} process moved to CPUs {sorted(rest)}")
        except OSError as exc:
            report.refused.append(f"CPU affinity {cpu}: {exc.strerror}")
    else:
        report.refused.append("CPU affinity: only one CPU available")
    if fifo_priority > 0:
        try:
            saved = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            _saved_policy = saved
            report.applied.append(f"SCHED_FIFO priority {fifo_priority}")
        except OSError as exc:
            report.refused.append(f"SCHED_FIFO priority {fifo_priority}: {exc.strerror}")
    if lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            report.applied.append("mlockall")
        else:
            report.refused.append(f"mlockall: {os.strerror(ctypes.get_errno())}")
    gc.collect()
    gc.freeze()
    report.applied.append("gc.freeze")
    return report


def _affinities() -> dict[int, set[int]]:
    """CPU affinity of every thread of this process now, by thread id."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            out[int(tid)] = os.sched_getaffinity(int(tid))
        except OSError:
            pass
    return out


_saved_affinity: dict[int, set[int]] | None = None


def restore() -> None:
    """Undo what :func:`apply` changed: gc.freeze, the CPU claims, the PM QoS request, the pinning of
    this thread and the others (so a second run in the same process can pin again), and this
    thread's scheduling policy (a process that runs a loop, then other work, does that work at
    its own priority, not the loop's SCHED_FIFO)."""
    global _qos_fd, _saved_affinity, _saved_policy
    gc.unfreeze()
    release_cpus()
    if _saved_policy is not None:
        try:
            os.sched_setscheduler(0, _saved_policy[0], _saved_policy[1])
        except OSError:
            pass
        _saved_policy = None
    if _saved_affinity is not None:
        for tid, cpus in _saved_affinity.items():
            try:
                os.sched_setaffinity(tid, cpus)
            except OSError:
                pass  # the thread has ended
        _saved_affinity = None
    if _qos_fd is not None:
        os.close(_qos_fd)  # closing the file ends the request
        _qos_fd = None
