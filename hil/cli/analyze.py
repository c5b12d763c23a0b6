"""``hil analyze mobility`` and ``hil analyze stiffness``: Hogan's Appendix II and III analyses.

:func:`register` adds both subcommands to the sub-parsers of ``hil analyze``; each sets
``func(args) -> int`` (the exit code). Bad input exits with code 2 and a message that names the
argument, the value and what is allowed: malformed values through argparse, inconsistent ones
(e.g. one angle per link) from the command itself.

Conventions (the issue's contract): links are uniform rods [m] of linear density RHO [kg/m];
q are relative joint angles in degrees, joint 1 from +x, joint i from link i−1; the end-point is
the tip of the last link; the task space is planar (x, y).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Callable

import numpy as np

from hil.cli.common import EXIT_USAGE, HELP

EXIT_BAD_INPUT = EXIT_USAGE


def _numbers(option: str, what: str, example: str, count: int | None = None,
             positive: bool = False) -> Callable[[str], list[float]]:
    """An argparse type: comma-separated finite numbers (optionally positive, exact count)."""

    def parse(text: str) -> list[float]:
        allowed = f"{what}, comma-separated, e.g. {example}"
        parts = [p.strip() for p in text.split(",")]
        values = []
        for p in parts:
            try:
                v = float(p)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{text!r}: {p!r} is not a number; give {allowed}")
            if not math.isfinite(v):
                raise argparse.ArgumentTypeError(f"{text!r}: {p!r} is not finite; give {allowed}")
            if positive and v <= 0:
                raise argparse.ArgumentTypeError(f"{text!r}: {p} is not > 0; give {allowed}")
            values.append(v)
        if count is not None and len(values) != count:
            raise argparse.ArgumentTypeError(
                f"{text!r} has {len(values)} value(s), {count} are needed; give {allowed}")
        return values

    parse.__name__ = option  # argparse names the type in some messages
    return parse


def _positive(option: str, what: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number; give {what}")
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{text!r} is not a positive finite number; give {what}")
        return v

    parse.__name__ = option
    return parse


def _fail(command: str, message: str) -> int:
    print(f"hil analyze {command}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _finite_or_none(v: float) -> float | None:
    """JSON has no infinity: an infinite apparent mass (singular arm) is written as null."""
    return float(v) if math.isfinite(v) else None


def _save(fig, path: str, option: str, command: str) -> int | None:
    try:
        fig.savefig(path, format="png", dpi=110)
    except OSError as exc:
        return _fail(command, f"{option}: cannot write {path!r}: {exc.strerror or exc}")
    return None


def run_mobility(args: argparse.Namespace) -> int:
    from control.mobility import effective_mass, mobility
    from control.model import planar_chain

    links, q_deg = args.links, args.q
    if len(q_deg) != len(links):
        return _fail("mobility", f"--q: got {len(q_deg)} angle(s) {q_deg} for {len(links)} link(s) "
                                 f"{links}; give one relative joint angle in degrees per link")
    arm = planar_chain(links, density=args.density, gravity=(0.0, 0.0, -9.81))
    q = np.radians(q_deg)
    mob = mobility(arm, q)
    endpoint = arm.endpoint(q)
    result = {
        "links": links,
        "density": args.density,
        "q_deg": q_deg,
        "endpoint": endpoint.tolist(),
        "W": mob.W.tolist(),
        "eigenvalues": mob.eigenvalues.tolist(),
        "eigenvectors": mob.eigenvectors.T.tolist(),  # one row per eigenvector
        "effective_mass_x": _finite_or_none(effective_mass(mob.W, np.array([1.0, 0.0]))),
        "effective_mass_y": _finite_or_none(effective_mass(mob.W, np.array([0.0, 1.0]))),
        "axis_mass": [_finite_or_none(v) for v in mob.axis_mass],
        "gyration_radii": [_finite_or_none(v) for v in mob.gyration_radii],
        "plot": args.plot,
    }
    if args.plot:
        from control.plotting import mobility_figure

        err = _save(mobility_figure(links, q, mob.W), args.plot, "--plot", "mobility")
        if err is not None:
            return err
    if args.json:
        print(json.dumps(result))
        return 0
    fmt = lambda v: "inf" if v is None else f"{v:.6g}"  # noqa: E731
    print(f"end-point        x = {endpoint[0]:.6g} m, y = {endpoint[1]:.6g} m")
    print(f"mobility W       [[{mob.W[0, 0]:.6g}, {mob.W[0, 1]:.6g}], "
          f"[{mob.W[1, 0]:.6g}, {mob.W[1, 1]:.6g}]] 1/kg")
    print(f"eigenvalues      {', '.join(f'{v:.6g}' for v in mob.eigenvalues)} 1/kg")
    print(f"effective mass   x: {fmt(result['effective_mass_x'])} kg, "
          f"y: {fmt(result['effective_mass_y'])} kg")
    if args.plot:
        print(f"plot             {args.plot}")
    return 0


def run_stiffness(args: argparse.Namespace) -> int:
    from control.model import planar_chain
    from control.stiffness_analysis import analyse_stiffness, reachability_map

    k11, k12, k22 = args.kx
    Kx = np.array([[k11, k12], [k12, k22]])
    if np.linalg.eigvalsh(Kx)[0] < -1e-12 * max(1.0, float(np.abs(Kx).max())):
        return _fail("stiffness", f"--kx: {args.kx} is not positive semi-definite; give K11,K12,K22 "
                                  "of a stiffness with K11 >= 0, K22 >= 0 and K12² <= K11 K22 [N/m]")
    arm = planar_chain(args.links, gravity=(0.0, 0.0, -9.81))
    q = np.radians(args.q)
    res = analyse_stiffness(arm, q, Kx)
    mono, bi = res.monoarticular, res.biarticular
    tolist = lambda a: None if a is None else a.tolist()  # noqa: E731
    result = {
        "links": args.links,
        "q_deg": args.q,
        "endpoint": res.endpoint.tolist(),
        "Kx": Kx.tolist(),
        "K0": res.K0.tolist(),
        "monoarticular": {"reachable": mono.reachable, "Ks": mono.Ks, "Ke": mono.Ke,
                          "residual": mono.residual, "K0": mono.K0.tolist(),
                          "Kx_achieved": tolist(mono.Kx)},
        "biarticular": {"reachable": bi.reachable, "Ks": bi.Ks, "Ke": bi.Ke, "Kt": bi.Kt,
                        "residual": bi.residual, "K0": bi.K0.tolist(),
                        "Kx_achieved": tolist(bi.Kx)},
        "map": None,
    }
    if args.map:
        from control.plotting import reachability_figure

        elbow = 1 if q[1] >= 0 else -1
        rmap = reachability_map(args.links, Kx, elbow=elbow, resolution=81)
        n_inside = int(rmap.inside.sum())
        title = (f"Kx = [[{k11:g}, {k12:g}], [{k12:g}, {k22:g}]] N/m, elbow {'+' if elbow > 0 else '-'}"
                 f", links {args.links[0]:g}, {args.links[1]:g} m")
        err = _save(reachability_figure(rmap, args.links, q, title), args.map, "--map", "stiffness")
        if err is not None:
            return err
        result["map"] = {
            "file": args.map,
            "resolution": int(rmap.xs.size),
            "workspace_points": n_inside,
            "fraction_reachable_monoarticular": float(rmap.monoarticular.sum()) / max(n_inside, 1),
            "fraction_reachable_biarticular": float(rmap.biarticular.sum()) / max(n_inside, 1),
        }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"end-point        x = {res.endpoint[0]:.6g} m, y = {res.endpoint[1]:.6g} m")
    print(f"joint stiffness  K0 = [[{res.K0[0, 0]:.6g}, {res.K0[0, 1]:.6g}], "
          f"[{res.K0[1, 0]:.6g}, {res.K0[1, 1]:.6g}]] N m/rad")
    print(f"mono-articular   {'reachable' if mono.reachable else 'not reachable'}: "
          f"Ks = {mono.Ks:.6g}, Ke = {mono.Ke:.6g} N m/rad (residual {mono.residual:.3g})")
    print(f"bi-articular     {'reachable' if bi.reachable else 'not reachable'}: "
          f"Ks = {bi.Ks:.6g}, Ke = {bi.Ke:.6g}, Kt = {bi.Kt:.6g} N m/rad (residual {bi.residual:.3g})")
    if args.map:
        print(f"map              {args.map}")
    return 0


def register(subparsers) -> None:
    """Add ``mobility`` and ``stiffness`` to the sub-parsers of ``hil analyze``."""
    p = subparsers.add_parser(
        "mobility", help="end-point mobility W = J I⁻¹ J' of a planar arm of uniform rods",
        description="End-point mobility (Hogan 1985, Appendix II) of a planar arm of uniform rods: "
                    "W, its eigenvalues, apparent masses along x and y, ellipse of gyration.")
    p.add_argument("--links", required=True, metavar="L1,L2,...",
                   type=_numbers("--links", "positive link lengths in m", "0.5,0.4", positive=True),
                   help="link lengths [m], one per link, e.g. 0.5,0.4")
    p.add_argument("--density", default=1.0, metavar="RHO",
                   type=_positive("--density", "a positive linear density in kg/m, e.g. 1.0"),
                   help="linear density of the rods [kg/m] (default 1)")
    p.add_argument("--q", required=True, metavar="Q1,Q2,...",
                   type=_numbers("--q", "one relative joint angle in degrees per link", "30,60"),
                   help="relative joint angles [deg]: joint 1 from +x, joint i from link i-1")
    p.add_argument("--plot", metavar="FILE", help="draw the arm and its ellipse of gyration (PNG)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run_mobility)

    s = subparsers.add_parser(
        "stiffness", help="joint stiffness K0 = J' Kx J and its actuator decomposition",
        description="Stiffness through actuators (Hogan 1985, Appendix III) for a two-link arm: "
                    "K0 = J' Kx J and the mono-articular (Ks, Ke) and bi-articular (Kt) actuator "
                    "stiffnesses that give it, or the closest non-negative ones.")
    s.add_argument("--links", required=True, metavar="L1,L2",
                   type=_numbers("--links", "two positive link lengths in m", "0.5,0.4", count=2,
                                 positive=True),
                   help="the two link lengths [m], e.g. 0.5,0.4")
    s.add_argument("--q", required=True, metavar="Q1,Q2",
                   type=_numbers("--q", "two relative joint angles in degrees", "30,90", count=2),
                   help="relative joint angles [deg]: shoulder from +x, elbow from link 1")
    s.add_argument("--kx", default=[1.0, 0.0, 1.0], metavar="K11,K12,K22",
                   type=_numbers("--kx", "the entries K11,K12,K22 of a symmetric end-point "
                                 "stiffness in N/m", "1,0,1", count=3),
                   help="wanted end-point stiffness [N/m] (default identity)")
    s.add_argument("--map", metavar="FILE", help="plot where in the workspace Kx is reachable (PNG)")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.set_defaults(func=run_stiffness)


def register_command(sub) -> None:
    """Add ``analyze`` (mobility, stiffness, bus-load) to ``hil``'s sub-parsers."""
    from hil.cli.bus_load import register as register_bus_load

    a = sub.add_parser("analyze", help=HELP["analyze"])
    asub = a.add_subparsers(dest="analysis", required=True)
    register(asub)
    register_bus_load(asub)
