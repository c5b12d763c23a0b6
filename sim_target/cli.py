"""``hil sim``: the simulated drives and F/T sensor as their own process, serving a CAN bus.

    hil sim --channel vcan0 --model planar2 [--mode lockstep|realtime] [--faults FILE]
            [--interface socketcan|virtual|inproc] [--rate HZ] [--fd] ...
    hil sim --protocol mit|odrive|cia402|moteus --config FILE [--interface socketcan|virtual|inproc]
            [--faults FILE] [--fault KEY=VALUE,...] ...

``--protocol hil`` (the default) serves the hil-arm drives and F/T sensor of ``--model`` on one
bus. ``--protocol mit`` or ``odrive`` serves the simulated devices of a config's ``[[joint]]``
tables (``sim_target/drive_server.py``): one bus per channel the joints name, on the config's
``[bus] interface`` unless ``--interface`` says otherwise, on the realtime clock; the arm, its
rate and its ``[sim]`` plant come from the config, and the hil-arm options are refused.
``cia402`` and ``moteus`` serve those drives the same way (CiA 402: SDO, NMT, SYNC, heartbeats,
EMCY; moteus: CAN FD when ``[bus] fd``), and the config's ``[ft]`` Robotous RFT beside them on its
channel; their faults are ``fault_code`` (an EMCY code, a moteus fault, the sensor's overload bits
with ``joints=ft``).

It serves until SIGTERM or SIGINT (or ``--duration`` seconds) and exits 0, printing one line
``hil sim: ready ...`` on stderr once the bus is open (wait for it, not for a fixed time) and a
summary at the end (``--json`` prints the summary as JSON on stdout). :func:`register` adds the
subcommand to ``hil``'s sub-parsers; ``python -m sim_target.cli ARGS`` runs it stand-alone.

``virtual`` and ``inproc`` are in-process buses: useful only when the controller runs in the same
process (tests run :func:`run_sim` in a thread); between processes use socketcan (vcan0).
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import select
import signal
import sys
import threading
import time

EXIT_OK, EXIT_USAGE = 0, 2
PROTOCOLS = ("hil", "mit", "odrive", "cia402", "moteus")
SERVED = ("cia402", "moteus")  # served with an [ft] sensor beside them (sim_target.drive_server.ServedTwins)
# What only --protocol hil reads: with a [[joint]] protocol the config says it, and a value given is refused.
_HIL_ONLY = ("channel", "model", "rate", "fd", "q0", "gravity", "links", "density", "substeps", "integrator",
             "viscous", "coulomb", "wall", "wall_stiffness", "wall_damping", "payload", "pulse", "watchdog_ms",
             "torque_limit", "encoder_cpr", "velocity_filter_hz", "ft_noise", "ft_bias", "seed", "wire_time",
             "bitrate", "data_bitrate", "protocol_version")


def _floats(option: str, count: tuple[int, ...] | None = None):
    def parse(text: str) -> list[float]:
        try:
            values = [float(p) for p in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} {text!r}: give comma-separated numbers")
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"{option} {text!r}: numbers must be finite")
        if count is not None and len(values) not in count:
            raise argparse.ArgumentTypeError(f"{option} {text!r}: give {' or '.join(map(str, count))} numbers")
        return values

    parse.__name__ = option
    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sim_target.models import GRAVITY, MODELS
    from sim_target.plant import INTEGRATORS

    p.add_argument("--protocol", choices=PROTOCOLS, default="hil",
                   help="hil: the hil-arm drives of --model on --channel; mit, odrive, cia402, moteus: the "
                        "[[joint]] drives of --config, a bus per channel they name (cia402, moteus: and its [ft] "
                        "sensor)")
    p.add_argument("--config", metavar="FILE", help="--protocol mit|odrive|cia402|moteus: the controller's config "
                                                     "([[joint]] tables, [robot], [loop] rate_hz, [sim], [ft])")
    p.add_argument("--channel", help="bus channel, e.g. vcan0 (--protocol hil; required there)")
    p.add_argument("--model", choices=MODELS, help="the simulated arm (--protocol hil; required there)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                   help="lockstep: one period per SYNC (deterministic; the default); realtime: follow the wall "
                        "clock (--protocol mit|odrive|cia402|moteus: always realtime)")
    p.add_argument("--faults", metavar="FILE", help="fault script, TOML or JSON (sim_target/faults.py; for "
                                                    "--protocol mit|odrive|cia402|moteus its [[joint]] drives' kinds: "
                                                    "sim_target/drive_faults.py)")
    p.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE,...",
                   help="--protocol mit|odrive|cia402|moteus: one fault, e.g. kind=silent,joints=elbow,"
                        "start_cycle=500 (repeatable; sim_target/drive_faults.py; cia402, moteus: kind=fault_code)")
    p.add_argument("--interface", choices=("socketcan", "virtual", "inproc"), default=None,
                   help="default: socketcan (--protocol hil), the config's [bus] interface (the [[joint]] protocols)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="control period = 1/HZ [default 1000]")
    p.add_argument("--fd", action="store_true", help="CAN FD: packed state, torque and F/T frames")
    p.add_argument("--q0", type=_floats("--q0"), metavar="DEG,...", help="initial joint angles [deg]")
    p.add_argument("--gravity", choices=tuple(GRAVITY), default="vertical")
    p.add_argument("--links", type=_floats("--links"), metavar="L1,L2,...", help="link lengths [m]")
    p.add_argument("--density", type=float, metavar="RHO", help="linear density of the rods [kg/m]")
    p.add_argument("--substeps", type=int, default=4)
    p.add_argument("--integrator", choices=INTEGRATORS, default="semi_implicit_euler")
    p.add_argument("--viscous", type=float, default=0.0, metavar="B", help="joint viscous friction [N m s/rad]")
    p.add_argument("--coulomb", type=float, default=0.0, metavar="C", help="joint Coulomb friction [N m]")
    p.add_argument("--wall", type=float, metavar="X", help="a wall at x = X [m] (default: free space)")
    p.add_argument("--wall-stiffness", type=float, default=5000.0, metavar="K")
    p.add_argument("--wall-damping", type=float, default=20.0, metavar="B")
    p.add_argument("--payload", type=float, default=0.0, metavar="KG", help="rigid body held at the end-point")
    p.add_argument("--pulse", type=_floats("--pulse", (4, 5)), action="append", default=[],
                   metavar="T,DUR,FX,FY[,FZ]", help="external force pulse [s, s, N...] (repeatable)")
    p.add_argument("--watchdog-ms", type=float, default=20.0, metavar="MS",
                   help="a drive latches WATCHDOG when no torque command came for this long; it arms on "
                        "the first torque-applying command after ENABLE")
    p.add_argument("--torque-limit", type=float, default=100.0, metavar="NM")
    p.add_argument("--encoder-cpr", type=int, metavar="N", help="encoder counts per revolution (default exact)")
    p.add_argument("--velocity-filter-hz", type=float, metavar="HZ")
    p.add_argument("--ft-noise", type=_floats("--ft-noise", (1, 2)), metavar="N[,NM]",
                   help="F/T noise standard deviation [N] (and [N m])")
    p.add_argument("--ft-bias", type=_floats("--ft-bias", (3, 6)), metavar="FX,FY,FZ[,TX,TY,TZ]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wire-time", action="store_true", help="emulate each frame's duration on the wire")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--data-bitrate", type=int, default=5_000_000)
    p.add_argument("--protocol-version", type=int, default=None,
                   help="the version the drives announce (to test the controller's refusal)")
    p.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                   help="run under SCHED_FIFO at this priority (1-99; needs root or CAP_SYS_NICE; 0: normal)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON on stdout")


def build_target(args):
    """The (SimTarget, Protocol) that ``args`` describe."""
    import numpy as np

    from drivers.protocol import PROTOCOL_VERSION, Protocol
    from sim_target.faults import load_faults
    from sim_target.models import build_sim_model
    from sim_target.plant import ForcePulse, FrictionSpec, WallSpec
    from sim_target.sensors import SensorSpec
    from sim_target.sim_spec import SimSpec, WireSpec
    from sim_target.target import SimTarget

    model = build_sim_model(args.model, args.gravity, args.links, args.density)
    n = model.nv
    q0 = args.q0 if args.q0 is not None else ([10.0, 80.0] if n == 2 else [10.0, 60.0, 30.0])
    if len(q0) != n:
        raise ValueError(f"--q0: {len(q0)} angles for the {n} joints of {args.model}")
    noise = args.ft_noise or [0.0]
    bias = (args.ft_bias or [0.0] * 3) + [0.0] * 3
    spec = SimSpec(
        wall=WallSpec(args.wall, args.wall_stiffness, args.wall_damping),
        substeps=args.substeps, watchdog_s=args.watchdog_ms / 1e3, torque_limit_nm=args.torque_limit,
        protocol_version=PROTOCOL_VERSION if args.protocol_version is None else args.protocol_version,
        fd=args.fd, mode=args.mode or "lockstep", friction=FrictionSpec(args.viscous, args.coulomb),
        payload_kg=args.payload,
        pulses=tuple(ForcePulse(p[0], p[1], tuple((p[2:] + [0.0])[:3])) for p in args.pulse),
        integrator=args.integrator,
        sensors=SensorSpec(args.encoder_cpr, args.velocity_filter_hz, noise[0],
                           noise[1] if len(noise) > 1 else 0.0, tuple(bias[:3]), tuple(bias[3:6]), args.seed),
        wire=WireSpec(args.bitrate, args.data_bitrate) if args.wire_time else None,
        faults=load_faults(args.faults) if args.faults else (),
    )
    protocol = Protocol(n)
    return SimTarget(model, protocol, 1.0 / args.rate, np.radians(q0), spec), protocol


def _sched_fifo(priority: int) -> None:
    """SCHED_FIFO for this process, so that replies leave as soon as SYNC arrives; a refusal
    (no permission) is said on stderr and the sim runs at normal priority."""
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ValueError(f"--sched-fifo {priority}: must be in {lo}..{hi} (or 0 for normal scheduling)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        print(f"hil sim: SCHED_FIFO {priority} refused ({exc.strerror}); running at normal priority",
              file=sys.stderr, flush=True)


def run_sim(args, stop: threading.Event | None = None, ready: threading.Event | None = None) -> int:
    """Serve the bus until ``stop`` is set (or SIGTERM/SIGINT in the main thread)."""
    from drivers.bus import BusSpec, open_bus

    stop = stop or threading.Event()
    if args.protocol != "hil":
        return run_drive_sim(args, stop, ready)
    missing = [f"--{name}" for name in ("channel", "model") if getattr(args, name) is None]
    if missing:
        raise ValueError(f"hil sim --protocol hil: {' and '.join(missing)} required (or --protocol "
                         "mit|odrive|cia402|moteus --config FILE)")
    if args.config is not None or args.fault:
        raise ValueError("hil sim --protocol hil: --config and --fault are for --protocol mit|odrive|cia402|moteus; "
                         "the hil-arm target takes --model, --channel and --faults FILE")
    args.mode = args.mode or "lockstep"
    args.interface = args.interface or "socketcan"
    if not args.rate > 0:
        raise ValueError(f"--rate {args.rate}: must be > 0")
    target, protocol = build_target(args)
    target.warm_up()
    if args.sched_fifo:
        _sched_fifo(args.sched_fifo)
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            handlers[sig] = signal.signal(sig, lambda *_: stop.set())
    bus = open_bus(BusSpec(args.interface, args.channel, args.fd, args.bitrate, args.data_bitrate,
                           receive_ids=target.read_ids(), receive_timestamps=False))
    if handlers:  # its own process (not a test's thread): everything built so far lives as
        # long as the process; out of the garbage collector's reach, a full collection no longer
        # walks it (in User-Mode Linux one took ~10 ms, three periods at 250 Hz without replies:
        # the controller's stale-state fault).
        gc.collect()
        gc.freeze()
    t_start = time.monotonic()
    try:
        print(f"hil sim: ready: {args.model} ({protocol.n_joints} joints) on {args.interface} "
              f"{args.channel!r}, {args.mode}, {'CAN FD' if args.fd else 'classic CAN'}, "
              f"{args.rate:g} Hz", file=sys.stderr, flush=True)
        if ready is not None:
            ready.set()
        period = target.period_s
        # On a socket, wait with select and let serve() read everything waiting: one system
        # call per frame plus one per wake-up (in User-Mode Linux each costs 10-35 us).
        try:
            fileno = bus.fileno()
        except NotImplementedError:
            fileno = None
        while not stop.is_set():
            if args.duration is not None and time.monotonic() - t_start >= args.duration:
                break
            timeout = period if args.mode == "realtime" else 0.05
            nxt = target.next_release_s()
            if nxt is not None:
                timeout = max(0.0, min(timeout, nxt - target.clock()))
            if fileno is not None:
                select.select([fileno], [], [], timeout)
            else:
                msg = bus.recv(timeout=timeout)
                if msg is not None:
                    target.process(msg, bus)
            target.serve(bus)  # drain the rest, tick (realtime), release due wire frames
    finally:
        bus.shutdown()
        for sig, h in handlers.items():
            signal.signal(sig, h)
    tx = target.sender.stats() if target.sender is not None else None
    summary = {"syncs": target.syncs, "plant_time_s": target.plant.t,
               "rejected_frames": target.rejected_frames, "faults_injected": dict(target.faults.counts),
               "drive_states": [d.state.name.lower() for d in target.drives],
               "tx_sent": tx.sent if tx else 0, "tx_failed": tx.failed if tx else 0,
               "tx_queue_full": tx.queue_full if tx else 0,
               "watchdog_trips": [{"joint": j + 1, "last_command_s": round(t_cmd, 6), "tripped_s": round(t_trip, 6)}
                                  for j, t_cmd, t_trip in target.watchdog_trips]}
    if args.json:
        print(json.dumps(summary), flush=True)
    print(f"hil sim: stopped after {summary['syncs']} SYNCs, {summary['plant_time_s']:.3f} s of plant time; "
          f"{summary['rejected_frames']} frames rejected, {summary['tx_failed']} sends failed",
          file=sys.stderr, flush=True)
    return EXIT_OK


def _hil_defaults() -> dict:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return vars(p.parse_args([]))


def drive_faults(args, origin_file: str | None):
    """The [[joint]] drives' fault script of ``--faults FILE`` and every ``--fault``."""
    from sim_target.drive_faults import load_drive_faults, parse_drive_faults, parse_fault_option

    faults = load_drive_faults(origin_file) if origin_file else ()
    if args.fault:
        faults += parse_drive_faults([parse_fault_option(t) for t in args.fault], "--fault")
    return faults


def drive_server(cfg, buses, faults=(), **kw):
    """The :class:`~sim_target.drive_server.DriveServer` of a config's [[joint]] drives (its arm,
    ``[robot] q_init_deg``, ``[sim]`` plant, ``[loop] rate_hz``, ``[limits] torque_nm``)."""
    # The command line is this layer's edge: the service's config is read here, inside the
    # function (tests/hil/test_layers.py lists it), and the server below gets plain values.
    from hil.controller import build_model
    from sim_target.drive_server import DriveServer, twin_spec

    return DriveServer(build_model(cfg), cfg.joints, cfg.robot.q_init_rad, twin_spec(cfg.sim), 1.0 / cfg.loop.rate_hz,
                       cfg.limits.torque_nm, buses, faults, **kw)


def run_drive_sim(args, stop: threading.Event, ready: threading.Event | None = None) -> int:
    """``hil sim --protocol mit|odrive|cia402|moteus --config FILE``: the config's [[joint]] drives served on a
    bus per channel (sim_target/drive_server.py) until ``stop`` (or SIGTERM/SIGINT)."""
    from hil.config import load_config
    from sim_target.drive_server import open_device_buses

    defaults = _hil_defaults()
    given = [f"--{d.replace('_', '-')}" for d in _HIL_ONLY if getattr(args, d) != defaults[d]]
    if given:
        raise ValueError(f"hil sim --protocol {args.protocol}: {', '.join(given)} apply to --protocol hil only; "
                         "the arm, its rate and its [sim] plant come from --config")
    if args.mode == "lockstep" and args.protocol in SERVED:
        raise ValueError(f"hil sim --protocol {args.protocol}: --mode lockstep is not served: the drives' time is "
                         "the wall clock (their timeouts, heartbeats and the sensor's stream run on it); drop --mode")
    if args.mode == "lockstep":
        raise ValueError(f"hil sim --protocol {args.protocol}: --mode lockstep needs a SYNC to step on, which "
                         "MIT-mode and ODrive drives have none of; they run realtime (drop --mode)")
    if args.config is None:
        raise ValueError(f"hil sim --protocol {args.protocol}: --config FILE is required (its [[joint]] tables "
                         "are the drives)")
    cfg = load_config(args.config)
    if not cfg.joints:
        raise ValueError(f"{args.config}: no [[joint]] tables: its drives speak hil-arm; use --protocol hil")
    other = sorted({f"{j.name} ({j.protocol})" for j in cfg.joints if j.protocol != args.protocol})
    if other:
        raise ValueError(f"hil sim --protocol {args.protocol}: the joints {other} of {args.config} speak another "
                         "protocol; one hil sim simulates one arm of one protocol")
    faults = drive_faults(args, args.faults)
    interface = args.interface or cfg.bus.interface
    served = args.protocol in SERVED
    ft = cfg.ft if served else None  # (MIT-mode and ODrive arms: the drives only, as before)
    if served:
        buses = open_device_buses(cfg.joints, interface, cfg.bus.bitrate, fd=cfg.bus.fd, ft=ft,
                                  data_bitrate=cfg.bus.data_bitrate)
    else:
        buses = open_device_buses(cfg.joints, interface, cfg.bus.bitrate)
    handlers = {}
    try:
        server = drive_server(cfg, buses, faults, **({"ft": ft, "gravity": cfg.robot.gravity_m_s2} if served else {}))
        if args.sched_fifo:
            _sched_fifo(args.sched_fifo)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                handlers[sig] = signal.signal(sig, lambda *_: stop.set())
            gc.collect()
            gc.freeze()  # (as the hil-arm target: no full collection walks what lives as long as the process)
        names = ", ".join(f"{j.name} {j.variant} id 0x{j.command_id:X} on {j.channel}" for j in cfg.joints)
        if served and server.twins.ft_twin is not None:
            names += f"; the F/T sensor {cfg.ft.device} 0x{cfg.ft.rx_id:X} on {cfg.ft.channel}"
        print(f"hil sim: ready: {args.protocol} ({len(cfg.joints)} joints: {names}) on {interface} "
              f"{list(server.channels)}, realtime{', CAN FD' if served and cfg.bus.fd else ''}, "
              f"{len(faults)} faults scripted", file=sys.stderr, flush=True)
        if ready is not None:
            ready.set()
        server.serve(stop, args.duration)
    finally:
        for bus in buses.values():
            bus.shutdown()
        for sig, h in handlers.items():
            signal.signal(sig, h)
    summary = server.summary()
    if args.json:
        print(json.dumps(summary), flush=True)
    states = ", ".join(f"{r['joint']} {r['state']}" for r in summary["joints"])
    if "ft" in summary:
        states += f"; F/T sensor: {summary['ft']['samples']} samples, {summary['ft']['overloaded']} overloaded"
    print(f"hil sim: stopped after {summary['devices_time_s']:.3f} s: {summary['frames_in']} frames in, "
          f"{summary['frames_out']} out, {summary['send_failures']} sends failed; {states}",
          file=sys.stderr, flush=True)
    return EXIT_OK


def _cmd(args) -> int:
    return run_sim(args)


def register(subparsers) -> None:
    """Add ``sim`` to ``hil``'s sub-parsers."""
    p = subparsers.add_parser("sim", help="the simulated drives and F/T sensor, serving a CAN bus",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=_cmd)


def main(argv=None) -> int:
    from hil.errors import HilError

    p = argparse.ArgumentParser(prog="hil sim", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_sim(args)
    except (HilError, ValueError) as exc:
        print(f"hil sim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    raise SystemExit(main())
