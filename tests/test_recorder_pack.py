"""The loop's packing of a cycle record (ControlLoop._pack_values / _static): bit for bit the
layout's float64 array, whatever the arrays look like, and the rarely-changing values re-read
whenever the smoother hands over a new object."""
import numpy as np
import pytest

from control.laws import Setpoint
from hil.controller import LawTerms
from hil.errors import LogError
from hil.loop import ControlLoop
from logs.schema import CycleLayout

N, M = 7, 6


class Stub:
    """What _pack_values needs of a ControlLoop."""

    _pack_values = ControlLoop._pack_values
    _static = ControlLoop._static

    def __init__(self, rng):
        self.layout = CycleLayout(N, M)
        self._record_bytes = 8 * self.layout.size
        self._static_cache = (None,) * 22
        self.q, self.dq, self.f_int = rng.normal(size=N), rng.normal(size=N), rng.normal(size=6)


def terms(rng, law=0):
    m, n = (rng.normal(size=M) for _ in range(4)), (rng.normal(size=N) for _ in range(6))
    x, v, fe, fv = m
    ti, tf, td, tg, tau, tp = n
    return LawTerms(law, x, v, fe, fv, ti, tf, td, tg, tau, tp)


def expected(loop, late, comp, t, sp, tau_lim, law, wrench, posture) -> bytes:
    given = {"wake_late_us": late, "compute_us": comp, "q": loop.q, "dq": loop.dq, "f_int": loop.f_int,
             "x": t.x, "v": t.v, "x0": sp.x0, "v0": sp.v0, "K": sp.K, "B": sp.B, "f_elastic": t.f_elastic,
             "f_viscous": t.f_viscous, "tau_impedance": t.tau_impedance, "tau_gravity": t.tau_gravity,
             "tau_cmd": t.tau, "tau_limited": tau_lim, "law": law, "M": sp.M, "tau_force": t.tau_force,
             "tau_dynamics": t.tau_dynamics, "wrench": wrench, "posture": posture[0],
             "posture_gains": posture[1:], "tau_posture": t.tau_posture}
    out = np.zeros(loop.layout.size)
    for name, (sl, _shape) in loop.layout.slices.items():
        out[sl] = np.ravel(np.asarray(given[name], dtype=float))
    return out.tobytes()


def setpoint(rng):
    return Setpoint(rng.normal(size=M), rng.normal(size=M), np.diag(rng.uniform(1, 9, M)),
                    np.diag(rng.uniform(1, 9, M)), np.eye(M))


def test_packing_is_the_layout_bit_for_bit_and_follows_new_objects():
    rng = np.random.default_rng(3)
    loop = Stub(rng)
    sp, wrench, posture = setpoint(rng), np.zeros(M), (rng.normal(size=N), 5.0, 0.5)
    for k in range(60):
        if k % 7 == 3:  # the smoother moves X0: a new setpoint with new x0, v0, the same gains
            sp = sp._replace(x0=sp.x0 + 1e-3, v0=rng.normal(size=M))
        if k == 20:
            sp = sp._replace(K=np.diag(rng.uniform(1, 9, M)), M=2.0 * np.eye(M))
        if k == 30:
            wrench = np.full(M, 0.25)
        if k == 40:
            posture = (posture[0], 6.0, 0.5)  # a gain changes, same target array
        law = 1 if k >= 50 else 0
        t = terms(rng, law)
        tau_lim = rng.normal(size=N)
        args = (3.0 + k, 200.0 - k, t, sp, tau_lim, law, wrench, posture)
        assert loop._pack_values(*args) == expected(loop, *args), k
    # Special values pass through untouched (-0.0, NaN with a payload, inf).
    t = terms(rng)
    t.x[:3] = (-0.0, np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", "<f8")[0], np.inf)
    args = (1.0, 2.0, t, sp, rng.normal(size=N), 0, wrench, posture)
    assert loop._pack_values(*args) == expected(loop, *args)


def test_odd_arrays_are_converted_and_wrong_sizes_named():
    rng = np.random.default_rng(4)
    loop = Stub(rng)
    sp = setpoint(rng)
    # An integer setpoint array, a Fortran-ordered gain, a non-contiguous law term.
    sp_odd = sp._replace(x0=np.arange(M), B=np.asfortranarray(rng.normal(size=(M, M))))
    t = terms(rng)
    t = t._replace(tau_gravity=rng.normal(size=2 * N)[::2])
    posture = (rng.normal(size=N), 1.0, 0.0)
    args = (1.0, 2.0, t, sp_odd, rng.normal(size=N), 0, np.zeros(M), posture)
    assert loop._pack_values(*args) == expected(loop, *args)
    with pytest.raises(LogError, match="tau_cmd has 6 values"):
        loop._pack_values(1.0, 2.0, t._replace(tau=np.zeros(6)), sp, rng.normal(size=N), 0, np.zeros(M), posture)
    with pytest.raises(LogError, match="x0 has 5 values"):
        loop._pack_values(1.0, 2.0, t, sp._replace(x0=np.zeros(5)), rng.normal(size=N), 0, np.zeros(M), posture)
