"""The machine a report was measured on, and the host's steal time of one of its CPUs."""
from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def machine() -> dict:
    import pinocchio
    import zenoh

    cpuinfo = _read("/proc/cpuinfo") or ""
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name")),
                 platform.processor() or "unknown")
    flags = next((ln for ln in cpuinfo.splitlines() if ln.startswith("flags")), "")
    u = platform.uname()
    return {
        "cpu_model": model, "cores": os.cpu_count(), "cores_allowed": len(os.sched_getaffinity(0)),
        "virtualized": " hypervisor" in flags,
        "kernel": f"{u.system} {u.release} {u.version}", "machine": u.machine,
        "clocksource": _read("/sys/devices/system/clocksource/clocksource0/current_clocksource") or "unknown",
        "cpuidle_driver": _read("/sys/devices/system/cpu/cpuidle/current_driver") or "unknown",
        "python": platform.python_version(), "numpy": np.__version__, "pinocchio": pinocchio.__version__,
        "zenoh": getattr(zenoh, "__version__", "unknown"),
        "load_average_start": list(os.getloadavg()),
    }


def steal_ns(cpu: int | None) -> int | None:
    """The host's steal time of ``cpu`` so far [ns]: time the hypervisor ran something else while
    this virtual CPU had work (``/proc/stat``, 8th field; None when unknown or no CPU given)."""
    if cpu is None:
        return None
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith(f"cpu{cpu} "):
                    return int(line.split()[8]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None
    return None


def steal_ms(before: int | None, after: int | None) -> float | None:
    return None if before is None or after is None else (after - before) / 1e6
