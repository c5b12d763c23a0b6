#!/usr/bin/env python3
"""Run the tests marked ``vcan`` on a real SocketCAN ``vcan0`` (DESIGN.md §7, layer 3).

    python tests/vcan/run.py [--mode auto|host|uml] [--timeout S] [--host-priority N] [--keep]
                             [--repeat N] [-- PYTEST_ARGS...]

- host: when this kernel can make vcan0 (``modprobe vcan``; ``ip link add dev vcan0 type vcan``),
  pytest runs here, and the vcan0 it created is deleted afterwards. An existing vcan0 is used as
  it is and left alone.
- uml: otherwise (this project's machines: CONFIG_CAN is not set), it boots User-Mode Linux
  with the host's root as the guest's root, and ``guest_init.sh`` loads the CAN modules, creates
  vcan0 and runs pytest inside; pytest's exit status comes back through a file. On the host,
  UML (its kernel and every guest process are host processes) runs at SCHED_FIFO
  ``--host-priority`` (default 10, 0 = off; root) with the host's PM QoS at 0 µs: at normal
  priority the vCPU it ran on was shared with the host's other work, and the Zenoh test missed
  2-14 % of its 250 Hz deadlines against 0.2-1 % with it (measured alternately, 3 runs each).

``auto`` (the default) tries host, then uml. Missing Debian packages (user-mode-linux, kmod,
iproute2, and gcc for ``xstate_shim.c``) are installed with apt-get when the runner is root.
The tests' output streams as they run; the exit status is pytest's. It fails, never passes,
when the guest reports no status, and when the time limit (``--timeout``, default 600 s, or
``$HIL_VCAN_TIMEOUT``) expires: then the whole UML process group is killed. Nothing is left
behind: the temporary directory, the UML processes (UML leaves children: the runner is their
subreaper and kills and reaps the group), vcan0 if it made it.

``--bench`` runs ``hil bench --only vcan`` (hil/bench/vcan.py: the loop's timing on vcan0, which
the tests never assert) on the same vcan0 instead of the tests; arguments after ``--`` go to it.

``--repeat N`` (``make test-vcan REPEAT=N``) runs the layer N times, each in a new guest (or
pytest process) with its own temporary directory, and prints a line a run (its outcome, its time,
the tests that failed, from pytest's JUnit XML) as it ends and all of them at the end: for anyone
checking a change for flakiness. Every run runs, whatever the earlier ones did.

Exit status: pytest's (with ``--repeat``, the first failed run's); 3 when the guest reported
none or setup failed; 4 on the time limit (per run); 2 on a usage or installation error.
"""
from __future__ import annotations

import argparse
import ctypes
import glob
import os
import select
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
UML = "/usr/bin/linux.uml"
# The exact boot line of DESIGN.md §7; init= is added per run.
UML_ARGS = ["mem=1G", "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "rw"]
UML_CONSOLE = ["con=null", "con0=fd:0,fd:1"]
GUEST_MARK = b"hil-vcan: guest init started"
EXIT_USAGE, EXIT_NO_STATUS, EXIT_TIMEOUT = 2, 3, 4
DEFAULT_PYTEST_ARGS = ["-m", "vcan", "tests/vcan"]
BENCH_ARGS = ["bench", "--only", "vcan"]  # python -m hil.cli ... (--bench)
PR_SET_CHILD_SUBREAPER = 36
DEFAULT_HOST_PRIORITY = 10  # SCHED_FIFO of UML on the host (host_realtime)
HARNESS_NICE = 10  # pytest runs this much nicer than hil sim / hil run (vcanlib.system_under_test)


class Job(NamedTuple):
    """What runs on vcan0: ``python -m MODULE ARGS...``, ``nice`` steps nicer than the processes
    under test (the tests' harness; 0 for the bench, whose loop is the process under test)."""

    module: str
    args: list[str]
    nice: int


def say(msg: str) -> None:
    print(f"[vcan] {msg}", file=sys.stderr, flush=True)


class RunnerError(Exception):
    def __init__(self, msg: str, code: int = EXIT_USAGE):
        super().__init__(msg)
        self.code = code


# --- packages ----------------------------------------------------------------------------------
def _have(path_or_cmd: str) -> bool:
    if path_or_cmd.startswith("/"):
        return os.path.exists(path_or_cmd)
    return shutil.which(path_or_cmd, path="/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin") is not None


def ensure_packages(needs: dict[str, str]) -> None:
    """needs: file or command -> Debian package. Installs the packages of those missing."""
    missing = sorted({pkg for what, pkg in needs.items() if not _have(what)})
    if not missing:
        return
    if os.geteuid() != 0:
        raise RunnerError(f"missing Debian packages {missing}; install them as root: "
                          f"apt-get install -y {' '.join(missing)}")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    cmd = ["apt-get", "install", "-y", "--no-install-recommends", *missing]
    say(f"installing {' '.join(missing)} (apt-get)")
    if subprocess.run(cmd, env=env, stdout=sys.stderr).returncode != 0:
        say("apt-get install failed; running apt-get update once and retrying")
        subprocess.run(["apt-get", "update"], env=env, stdout=sys.stderr, check=False)
        if subprocess.run(cmd, env=env, stdout=sys.stderr).returncode != 0:
            raise RunnerError(f"apt-get install {' '.join(missing)} failed")
    still = sorted(what for what in needs if not _have(what))
    if still:
        raise RunnerError(f"still missing after apt-get install: {still}")


# --- processes ---------------------------------------------------------------------------------
def become_subreaper() -> None:
    """Orphans of our children (UML leaves some) are re-parented to us, so we can reap them."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def reap_all(timeout_s: float = 5.0) -> None:
    """Wait for every child and adopted orphan (best effort, bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            time.sleep(0.02)


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


# --- host mode ---------------------------------------------------------------------------------
def vcan0_exists() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


def try_host_vcan0() -> tuple[bool, bool]:
    """(usable, created_by_us)."""
    if vcan0_exists():
        return True, False
    if os.geteuid() != 0 or not (_have("ip") and _have("modprobe")):
        return False, False
    subprocess.run(["modprobe", "vcan"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    r = subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if r.returncode != 0:
        return False, False
    ok = (subprocess.run(["ip", "link", "set", "vcan0", "mtu", "72"]).returncode == 0
          and subprocess.run(["ip", "link", "set", "up", "vcan0"]).returncode == 0)
    if not ok:
        delete_vcan0()
        return False, False
    return True, True


def delete_vcan0() -> None:
    subprocess.run(["ip", "link", "delete", "vcan0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run_host(python: str, job: Job, timeout_s: float, tmp: Path) -> int:
    env = dict(os.environ, HIL_VCAN_RUNNER="host", TMPDIR=str(tmp / "tmp"), PYTHONUNBUFFERED="1",
               HIL_VCAN_HARNESS_NICE=str(job.nice))
    (tmp / "tmp").mkdir()
    # The harness runs nicer than the processes under test (tests/vcan/vcanlib.py).
    cmd = ["nice", "-n", str(job.nice), python, "-m", job.module, *job.args]
    say(f"vcan0 is up on this host; running {shlex.join(cmd)}")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, start_new_session=True)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        say(f"FAILED: time limit of {timeout_s:g} s reached; killing the tests")
        return EXIT_TIMEOUT
    finally:
        kill_group(proc.pid)
        proc.wait()


# --- UML mode ----------------------------------------------------------------------------------
def build_shim(tmp: Path) -> Path:
    so = tmp / "xstate_shim.so"
    r = subprocess.run(["gcc", "-O2", "-Wall", "-shared", "-fPIC", "-o", str(so),
                        str(HERE / "xstate_shim.c"), "-ldl"], capture_output=True, text=True)
    if r.returncode != 0:
        raise RunnerError(f"cannot build {HERE / 'xstate_shim.c'}:\n{r.stderr}")
    return so


_RUNNER_VARS = {"HIL_VCAN_DIR", "HIL_VCAN_REPO", "HIL_VCAN_PYTHON", "HIL_VCAN_ARGS", "HIL_VCAN_COLOR",
                "HIL_VCAN_MODULE", "HIL_VCAN_REPEAT",
                "HIL_VCAN_COLUMNS", "HIL_VCAN_RUNNER", "HIL_VCAN_HARNESS_NICE", "HIL_VCAN_MODE",
                "HIL_VCAN_TIMEOUT", "HIL_VCAN_HOST_PRIORITY"}


def write_init(tmp: Path, python: str, job: Job) -> Path:
    """A per-run init that sets the guest's parameters and runs guest_init.sh (kept in the repo)."""
    color = "yes" if sys.stdout.isatty() else "no"
    columns = shutil.get_terminal_size((100, 24)).columns
    # Test knobs (HIL_VCAN_RATE_HZ...) reach the guest; the init has no environment of its own.
    knobs = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in sorted(os.environ.items())
                    if k.startswith("HIL_VCAN_") and k not in _RUNNER_VARS)
    init = tmp / "init"
    init.write_text(
        "#!/bin/sh\n"
        f"export HIL_VCAN_DIR={shlex.quote(str(tmp))}\n"
        f"export HIL_VCAN_REPO={shlex.quote(str(REPO))}\n"
        f"export HIL_VCAN_PYTHON={shlex.quote(python)}\n"
        f"export HIL_VCAN_MODULE={shlex.quote(job.module)}\n"
        f"export HIL_VCAN_ARGS={shlex.quote(shlex.join(job.args))}\n"
        f"export HIL_VCAN_HARNESS_NICE={job.nice}\n"
        f"export HIL_VCAN_COLOR={color}\n"
        f"export HIL_VCAN_COLUMNS={columns}\n"
        + knobs
        + f"exec /bin/sh {shlex.quote(str(HERE / 'guest_init.sh'))}\n")
    init.chmod(0o755)
    return init


def host_realtime(priority: int):
    """What the host does for the guest while it runs: (preexec function for UML's process, the
    open /dev/cpu_dma_latency file or None, a line saying what was applied or refused).

    UML's kernel and every guest process are host processes (children of the one started here),
    so SCHED_FIFO set before exec reaches them all: on the host they then preempt everything
    else, as the processes under test do inside the guest. A 0 held in /dev/cpu_dma_latency keeps
    the host's CPUs out of deep idle states while the guest sleeps between cycles (as the loop
    itself asks on a normal machine, [loop] cpu_dma_latency_us)."""
    if priority <= 0:
        return None, None, "host real-time settings off (--host-priority 0)"
    said = []
    preexec = None
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise RunnerError(f"--host-priority {priority}: allowed are 0 (off) or {lo}..{hi}")
    try:  # check now, in the runner, rather than fail silently in the child
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        os.sched_setscheduler(0, old[0], old[1])

        def preexec():
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        said.append(f"UML at SCHED_FIFO {priority} on the host")
    except PermissionError:
        said.append(f"SCHED_FIFO {priority} refused (not root): UML runs at normal priority")
    pm_qos = None
    try:
        pm_qos = open("/dev/cpu_dma_latency", "wb", buffering=0)
        pm_qos.write((0).to_bytes(4, "little"))
        said.append("host PM QoS cpu_dma_latency 0")
    except OSError as exc:
        if pm_qos is not None:
            pm_qos.close()
            pm_qos = None
        said.append(f"host PM QoS not held ({exc.strerror})")
    return preexec, pm_qos, "; ".join(said)


def run_uml(python: str, job: Job, timeout_s: float, tmp: Path, limit_s: float,
            host_priority: int = 0) -> int:
    """Boot UML, stream its console, return the job's exit status. timeout_s: what is left of
    the overall limit limit_s."""
    modules = glob.glob("/usr/lib/uml/modules/*/kernel/drivers/net/can/vcan.ko")
    if not modules:
        raise RunnerError("user-mode-linux is installed but has no vcan.ko under /usr/lib/uml/modules")
    shim = build_shim(tmp)
    init = write_init(tmp, python, job)
    (tmp / "uml-home").mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("TMPDIR", "LD_PRELOAD")}
    env.update(HOME=str(tmp / "uml-home"),  # UML's ~/.uml/<umid>/ (mconsole) goes here
               LD_PRELOAD=str(shim))
    cmd = [UML, *UML_ARGS, f"init={init}", *UML_CONSOLE]
    say(f"this kernel cannot create vcan0; booting User-Mode Linux: {shlex.join(cmd)}")
    preexec, pm_qos, said = host_realtime(host_priority)
    say(said)
    t0 = time.monotonic()
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True, preexec_fn=preexec)
    except BaseException:
        if pm_qos is not None:
            pm_qos.close()
        raise
    boot_log = bytearray()
    streaming = False
    timed_out = False
    out = sys.stdout.buffer
    fd = proc.stdout.fileno()
    try:
        deadline = t0 + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                timed_out = True
                break
            ready, _, _ = select.select([fd], [], [], min(remaining, 1.0))
            if not ready:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                break  # UML closed its console: it has powered off (or died)
            chunk = chunk.replace(b"\r\n", b"\n")
            if streaming:
                out.write(chunk)
                out.flush()
                continue
            boot_log += chunk
            i = boot_log.find(GUEST_MARK)
            if i >= 0:
                streaming = True
                say(f"guest booted in {time.monotonic() - t0:.1f} s")
                out.write(bytes(boot_log[i:]))
                out.flush()
    finally:
        kill_group(proc.pid)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        proc.stdin.close()
        proc.stdout.close()
        reap_all()
        if pm_qos is not None:
            pm_qos.close()
    if group_alive(proc.pid):
        say(f"WARNING: UML processes of group {proc.pid} survived SIGKILL")
    if timed_out:
        if not streaming:
            sys.stderr.buffer.write(bytes(boot_log[-4000:]))
        say(f"FAILED: time limit of {limit_s:g} s reached; killed User-Mode Linux "
            f"(process group {proc.pid}). Raise it with --timeout or HIL_VCAN_TIMEOUT.")
        return EXIT_TIMEOUT
    status_file = tmp / "status"
    text = status_file.read_text().strip() if status_file.exists() else None
    say(f"User-Mode Linux ran {time.monotonic() - t0:.1f} s")
    if text is None or not text.isdigit():
        if not streaming:
            sys.stderr.buffer.write(bytes(boot_log[-6000:]))
        why = "no status file" if text is None else repr(text)
        say(f"FAILED: the guest reported no pytest exit status ({why}); see its console above")
        return EXIT_NO_STATUS
    return int(text)


# --- main --------------------------------------------------------------------------------------
def default_python() -> str:
    venv = REPO / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    else:
        extra = []
    p = argparse.ArgumentParser(prog="tests/vcan/run.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=("auto", "host", "uml"), default=os.environ.get("HIL_VCAN_MODE", "auto"),
                   help="auto: vcan0 on this host if it can make one, else User-Mode Linux")
    p.add_argument("--timeout", type=float, default=float(os.environ.get("HIL_VCAN_TIMEOUT", "600")),
                   help="overall time limit [s] (default 600)")
    p.add_argument("--host-priority", type=int,
                   default=int(os.environ.get("HIL_VCAN_HOST_PRIORITY", DEFAULT_HOST_PRIORITY)),
                   help=f"UML mode: SCHED_FIFO priority of User-Mode Linux on the host, 0 = normal "
                        f"(default {DEFAULT_HOST_PRIORITY}; needs root)")
    p.add_argument("--keep", action="store_true", help="keep the run's temporary directory (pytest's tmp_path)")
    p.add_argument("--python", default=default_python(), help="the project's python (default .venv/bin/python)")
    p.add_argument("--bench", action="store_true",
                   help="run `hil bench --only vcan` on vcan0 instead of the tests (arguments after -- go "
                        "to hil bench, e.g. -- --quick --out docs/bench-vcan.md)")
    p.add_argument("--repeat", type=int, default=int(os.environ.get("HIL_VCAN_REPEAT", "1")), metavar="N",
                   help="run the layer N times, each in a new guest, a line a run (default 1)")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error(f"--repeat {args.repeat}: allowed are 1 or more runs")
    top = os.sched_get_priority_max(os.SCHED_FIFO)
    if not 0 <= args.host_priority <= top:
        p.error(f"--host-priority {args.host_priority}: allowed are 0 (off) or 1..{top} (SCHED_FIFO)")
    if args.bench:
        return args, [*BENCH_ARGS, *extra]
    return args, [*DEFAULT_PYTEST_ARGS, *extra]


def _interrupt(signum, _frame):
    raise KeyboardInterrupt(f"signal {signum}")


def junit_outcome(path: Path) -> str:
    """'N tests, F failed, E errors' and the names of those that did not pass, from pytest's
    JUnit XML; what is missing when pytest wrote none."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        return f"no test report ({type(exc).__name__})"
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    tests = sum(int(s.get("tests", 0)) for s in suites)
    bad = []
    for case in root.iter("testcase"):
        for kind in ("failure", "error"):
            if case.find(kind) is not None:
                bad.append(f"{case.get('name')} ({kind})")
    skipped = sum(int(s.get("skipped", 0)) for s in suites)
    line = f"{tests} tests, {len(bad)} not passed" + (f", {skipped} skipped" if skipped else "")
    return line + (": " + ", ".join(bad) if bad else "")


def run_once(args: argparse.Namespace, job_args: list[str], python: str) -> tuple[int, str]:
    """One run of the layer (or the bench) in its own temporary directory: (exit status, its
    outcome)."""
    t0 = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="hil-vcan-"))
    junit = tmp / "junit.xml"  # the guest sees the host's /tmp as it is (hostfs)
    if args.bench:
        job = Job("hil.cli", job_args, 0)
    else:
        job = Job("pytest", [*job_args, f"--junit-xml={junit}"], HARNESS_NICE)
    created = False
    try:
        mode = args.mode
        if mode in ("auto", "host"):
            if mode == "host" or os.geteuid() == 0:
                ensure_packages({"ip": "iproute2", "modprobe": "kmod"})
            usable, created = try_host_vcan0()
            if usable:
                mode = "host"
            elif mode == "host":
                raise RunnerError("--mode host: this kernel cannot create vcan0 (no CAN support, or not root)")
            else:
                mode = "uml"
        if mode == "host":
            rc = run_host(python, job, args.timeout, tmp)
        else:
            ensure_packages({UML: "user-mode-linux", "insmod": "kmod", "ip": "iproute2",
                             "gcc": "gcc", "/usr/include/stdio.h": "libc6-dev"})
            rc = run_uml(python, job, args.timeout - (time.monotonic() - t0), tmp, args.timeout,
                         args.host_priority)
        outcome = "hil bench" if args.bench else junit_outcome(junit)
    except RunnerError as exc:
        say(f"error: {exc}")
        rc, outcome = exc.code, f"error: {exc}"
    finally:
        if created:
            delete_vcan0()
        if args.keep:
            say(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    verdict = "passed" if rc == 0 else f"FAILED (exit status {rc})"
    return rc, f"{verdict} in {time.monotonic() - t0:.0f} s: {outcome}"


def main(argv: list[str] | None = None) -> int:
    args, job_args = parse_args(sys.argv[1:] if argv is None else argv)
    python = os.path.abspath(args.python)
    if not os.access(python, os.X_OK):
        say(f"{python} is not an executable python; run `make install` first")
        return EXIT_USAGE
    become_subreaper()
    t0 = time.monotonic()
    # SIGTERM/SIGHUP (CI cancelling, a closed terminal) clean up like Ctrl-C.
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)
    lines, first_bad, passed = [], 0, 0
    try:
        for i in range(args.repeat):
            rc, line = run_once(args, job_args, python)
            lines.append(f"run {i + 1}/{args.repeat} {time.strftime('%H:%M:%S')}: {line}")
            say(lines[-1])
            passed += rc == 0
            if rc != 0 and first_bad == 0:
                first_bad = rc
    except KeyboardInterrupt:
        say("interrupted")
        first_bad = 130
    if args.repeat > 1:
        say(f"{passed} of {args.repeat} runs passed:")
        for line in lines:
            say("  " + line)
    say(f"exit status {first_bad}; {time.monotonic() - t0:.1f} s in all")
    return first_bad


if __name__ == "__main__":
    sys.exit(main())
