#!/bin/sh
# PID 1 of the User-Mode Linux guest that tests/vcan/run.py boots (DESIGN.md §7).
#
# The guest's root is the host's root (hostfs), so the repo, the venv and the host's /tmp are
# all here, and every write lands on the host. run.py passes, in the environment:
#   HIL_VCAN_DIR     the run's temporary directory on the host (status file, HOME, TMPDIR)
#   HIL_VCAN_REPO    the repo root
#   HIL_VCAN_PYTHON  the project's venv python
#   HIL_VCAN_MODULE  what to run: "pytest" (the tests), or "hil.cli" (run.py --bench: hil bench)
#   HIL_VCAN_ARGS    its arguments, shell-quoted
#   HIL_VCAN_HARNESS_NICE  how much nicer than the processes under test it runs (0 for the bench)
#   HIL_VCAN_COLOR   "yes" or "no": whether pytest may colour its output
# It mounts what the tests need, loads the CAN modules, creates vcan0 (mtu 72: CAN FD), runs
# pytest, writes pytest's exit status to $HIL_VCAN_DIR/status (the guest's own exit status does
# not reach the host) and powers off. If PID 1 exits, the kernel panics, so this script never
# exits: every path ends in `poweroff -f`. A setup failure is written as "setup-failed: ..."
# instead of a number, and run.py fails on anything but a number.

export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
STATUS="$HIL_VCAN_DIR/status"

finish() {
    echo "$1" > "$STATUS.tmp" && mv "$STATUS.tmp" "$STATUS"
    sync
    poweroff -f
    sleep 60 # poweroff -f does not return; never let PID 1 exit
}

step() { # step DESCRIPTION COMMAND...: run it, or finish with setup-failed
    what="$1"
    shift
    if ! "$@"; then
        echo "hil-vcan: setup failed: $what" >&2
        finish "setup-failed: $what"
    fi
}

echo "hil-vcan: guest init started ($(uname -r))"
step "mount /proc" mount -t proc proc /proc
step "mount /sys" mount -t sysfs sysfs /sys
step "mkdir /dev/shm" mkdir -p /dev/shm
step "mount tmpfs on /dev/shm (Zenoh needs it)" mount -t tmpfs -o mode=1777 tmpfs /dev/shm
step "ip link set lo up" ip link set lo up

MODULES="/usr/lib/uml/modules/$(uname -r)/kernel"
if [ ! -d "$MODULES" ]; then
    echo "hil-vcan: no UML modules for $(uname -r) under /usr/lib/uml/modules" >&2
    finish "setup-failed: no modules directory $MODULES"
fi
for m in net/can/can.ko net/can/can-raw.ko drivers/net/can/dev/can-dev.ko drivers/net/can/vcan.ko; do
    step "insmod $m" insmod "$MODULES/$m"
done
step "ip link add dev vcan0 type vcan" ip link add dev vcan0 type vcan
step "ip link set vcan0 mtu 72 (CAN FD)" ip link set vcan0 mtu 72
step "ip link set up vcan0" ip link set up vcan0
# vcan delivers a frame in the NET_RX softirq. When softirqs pile up the kernel defers them to
# ksoftirqd, a normal-priority thread: behind the harness and Zenoh's threads on this one CPU,
# frames then arrived tens of ms late and in bursts (three SYNCs without replies: a stale-state
# fault). Above the processes under test (SCHED_FIFO 40), as real-time kernels run their
# interrupt threads, frames are delivered at once. (At 40 itself, 4 % of deadlines were missed
# against 2 % at 50, measured on the Zenoh test.)
for d in /proc/[0-9]*; do
    case "$(cat "$d/comm" 2>/dev/null)" in
        ksoftirqd/*) step "SCHED_FIFO 50 for $(cat "$d/comm")" chrt -f -p 50 "${d#/proc/}" ;;
    esac
done
# No RT throttle in here. It stops every SCHED_FIFO task for the rest of a second once they have
# run 950 ms of it: both processes under test for up to 50 ms, a stale-state or watchdog fault.
# It fired (`sched: RT throttling activated`) at 250 Hz with the guest's CPU 70-95 % busy, and at
# 100 Hz, 26-68 % busy on average, when other real-time work ran on the host: time UML's process
# was off the host's CPU is charged to the guest task it was running. A runaway real-time task
# in here is still caught: the harness then never runs, and the runner's time limit kills the guest.
step "no RT throttling (sched_rt_runtime_us = -1)" sh -c 'echo -1 > /proc/sys/kernel/sched_rt_runtime_us'

VENV="$(dirname "$(dirname "$HIL_VCAN_PYTHON")")"
export HOME="$HIL_VCAN_DIR/home"
# TMPDIR (pytest's tmp_path: the runs' MCAP files) is a tmpfs in the guest's memory: writing to
# the host's /tmp goes through hostfs, whose host system calls UML's kernel makes without being
# preemptible, stalling the processes under test. It is copied to $HIL_VCAN_DIR/tmp at the end
# (the runner's --keep keeps that).
export TMPDIR="/run/hil-vcan-tmp"
export VIRTUAL_ENV="$VENV"
export PATH="$VENV/bin:$PATH"
export LANG=C.UTF-8
export PYTHONUNBUFFERED=1
export MPLBACKEND=Agg
export OPENBLAS_NUM_THREADS=1  # one CPU in here
export HIL_VCAN_RUNNER=uml
export TERM=dumb
export COLUMNS="${HIL_VCAN_COLUMNS:-100}"
if [ "$HIL_VCAN_COLOR" = yes ]; then export PY_COLORS=1; else export PY_COLORS=0; fi
step "mkdir HOME and TMPDIR" mkdir -p "$HOME" "$TMPDIR" "$HIL_VCAN_DIR/tmp"
step "tmpfs on TMPDIR" mount -t tmpfs -o mode=1777,size=768m tmpfs "$TMPDIR"
step "cd $HIL_VCAN_REPO" cd "$HIL_VCAN_REPO"

echo "hil-vcan: vcan0 is up in the guest; running $HIL_VCAN_MODULE"
eval "set -- $HIL_VCAN_ARGS"
# The harness runs nicer than the processes under test (tests/vcan/vcanlib.py: system_under_test).
nice -n "$HIL_VCAN_HARNESS_NICE" "$HIL_VCAN_PYTHON" -m "$HIL_VCAN_MODULE" "$@"
rc=$?
cp -a "$TMPDIR/." "$HIL_VCAN_DIR/tmp/" || echo "hil-vcan: could not copy $TMPDIR back to the host" >&2
finish "$rc"
