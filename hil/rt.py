"""Real-time settings for the loop thread: CPU affinity, SCHED_FIFO, mlockall, gc.freeze.

Each is applied where permitted and reported either way (``RtReport``); none is silently
assumed. The loop's CPU is kept for the loop: every other thread of the process (Zenoh's
runtime) and the MCAP writer process are moved to the remaining CPUs. On this 2-core machine
that pinning took deadline misses of the 2-link demo from ~40 to ~0 in 3 s (measured).

SCHED_FIFO with a loop that spins the whole period would hit the kernel's RT throttling
(sched_rt_runtime_us, 95 % by default) and be stopped for 50 ms a second, so it is only for
configs that sleep (spin_us well below the period).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import threading
from dataclasses import dataclass, field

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


def apply(cpu: int | None, fifo_priority: int, lock_memory: bool, writer_pid: int | None,
          cpu_latency_us: int = -1) -> RtReport:
    """Apply the settings to the calling thread (the loop); returns what took effect."""
    global _saved_affinity, _saved_policy
    report = RtReport()
    hold_cpu_latency(cpu_latency_us, report)
    if cpu is not None:
        _saved_affinity = _affinities()
        rest = other_cpus(cpu, os.sched_getaffinity(0))
        try:
            os.sched_setaffinity(0, {cpu})
            report.applied.append(f"loop thread pinned to CPU {cpu}")
            pin_other_threads(rest, report)
            if writer_pid is not None:
                os.sched_setaffinity(writer_pid, rest)
                report.applied.append(f"MCAP writer process moved to CPUs {sorted(rest)}")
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
    """Undo what :func:`apply` changed: gc.freeze, the PM QoS request, and the CPU pinning of
    this thread and the others (so a second run in the same process can pin again), and this
    thread's scheduling policy (a process that runs a loop, then other work, does that work at
    its own priority, not the loop's SCHED_FIFO)."""
    global _qos_fd, _saved_affinity, _saved_policy
    gc.unfreeze()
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
