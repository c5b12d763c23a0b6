"""Setpoint validation (every branch) and smoothing."""
import json
from pathlib import Path

import numpy as np
import pytest

from hil.config import embedded_default
from hil.errors import SetpointError
from control.laws import Law
from hil.setpoint import SetpointRequest, parse_setpoint
from hil.smoother import Smoother

CFG = embedded_default()


def parse(msg):
    return parse_setpoint(json.dumps(msg) if not isinstance(msg, (bytes, str)) else msg, CFG.limits, 2)


def test_accepts_scalar_diagonal_and_matrix_gains():
    np.testing.assert_array_equal(parse({"K": 400}).K, 400 * np.eye(2))
    np.testing.assert_array_equal(parse({"K": [400, 200]}).K, np.diag([400, 200]))
    np.testing.assert_array_equal(parse({"B": [[20, 1], [1, 10]]}).B, [[20, 1], [1, 10]])
    req = parse({"x0": [0.5, 0.3], "v0": [0.0, 0.1]})
    assert req.K is None and req.B is None
    np.testing.assert_array_equal(req.x0, [0.5, 0.3])


REFUSED = [
    (b"{not json", "not valid JSON"),
    ("[1, 2]", "must be a JSON object"),
    ({}, "empty setpoint"),
    ({"stiffness": 3}, r"unknown setpoint key\(s\) \['stiffness'\]"),
    ({"x0": [0.5]}, "x0 = \\[0.5\\]: must be a list of 2 numbers"),
    ({"x0": [0.5, "a"]}, "must be numbers"),
    ({"x0": [0.5, float("nan")]}, "must be finite"),
    ({"x0": [5.0, 0.0]}, "outside the workspace box"),
    ({"K": [[300, 10], [0, 300]]}, "must be symmetric"),
    ({"K": [[-1, 0], [0, 300]]}, "positive semi-definite"),
    ({"K": 1e6}, "exceeds the limit 5000 N/m"),
    ({"B": 1e6}, "exceeds the limit 500 N s/m"),
    ({"K": [1, 2, 3]}, r"shape \(3,\) not allowed"),
]


@pytest.mark.parametrize("msg,reason", REFUSED, ids=[str(r[0]) for r in REFUSED])
def test_refused_with_a_reason(msg, reason):
    with pytest.raises(SetpointError, match=reason):
        parse(msg if isinstance(msg, (bytes, str)) else json.dumps(msg).replace("NaN", "NaN"))


def test_smoother_rate_limits_x0_and_gains_and_stays_psd():
    sm = Smoother(CFG.controller, np.array([0.4, 0.4]))
    sm.apply(SetpointRequest(x0=np.array([0.6, 0.4]), K=np.array([[1300.0, 400.0], [400.0, 500.0]])))
    dt = 1e-3
    xs, Ks = [], []
    for _ in range(1000):
        a = sm.step(dt)
        xs.append(a.x0.copy())
        Ks.append(a.K.copy())
    steps = np.linalg.norm(np.diff(xs, axis=0), axis=1)
    assert steps.max() <= CFG.controller.max_x0_speed_m_s * dt + 1e-12
    np.testing.assert_allclose(xs[-1], [0.6, 0.4])
    kstep = np.abs(np.diff(Ks, axis=0)).max()
    assert kstep <= CFG.controller.max_stiffness_rate_n_m_s * dt + 1e-9
    np.testing.assert_allclose(Ks[-1], [[1300.0, 400.0], [400.0, 500.0]])
    assert min(np.linalg.eigvalsh(K).min() for K in Ks) >= -1e-9


def test_a_refused_setpoint_leaves_the_target_untouched():
    sm = Smoother(CFG.controller, np.array([0.4, 0.4]))
    before = sm.target
    with pytest.raises(SetpointError):
        sm.apply(parse({"K": [[300, 10], [0, 300]]}))
    assert sm.target is before


def test_hold_stops_at_the_active_x0():
    sm = Smoother(CFG.controller, np.array([0.4, 0.4]))
    sm.apply(SetpointRequest(x0=np.array([0.6, 0.4]), v0=np.array([0.1, 0.0])))
    for _ in range(100):
        sm.step(1e-3)
    here = sm.active.x0.copy()
    sm.hold()
    for _ in range(100):
        a = sm.step(1e-3)
    np.testing.assert_allclose(a.x0, here)
    assert np.all(a.v0 == 0.0)


def test_inertia_and_law_are_validated():
    np.testing.assert_array_equal(parse({"M": 2.0}).M, 2.0 * np.eye(2))
    assert parse({"law": "inertia"}).law is Law.INERTIA
    with pytest.raises(SetpointError, match="below the limit 0.2 kg"):
        parse({"M": [2.0, 0.0]})
    with pytest.raises(SetpointError, match=r"law = 'admittance': allowed are \['stiffness', 'inertia'\]"):
        parse({"law": "admittance"})


def test_orientation_is_smoothed_along_the_geodesic_on_so3():
    import dataclasses

    import pinocchio as pin

    from hil.config import load_config

    cfg = load_config(Path(__file__).parent.parent.parent / "hil" / "configs" / "panda-embedded.toml")
    c = dataclasses.replace(cfg.controller, x0_m=(0.4, 0.0, 0.5, np.pi - 0.01, 0.0, 0.0))
    # Start near the same rotation written the other way round (|r| close to pi).
    start = np.array([0.4, 0.0, 0.5, -(np.pi - 0.03), 0.0, 0.0])
    sm = Smoother(c, start)
    angles = []
    for _ in range(200):
        a = sm.step(1e-3)
        R = pin.exp3(a.x0[3:])
        angles.append(np.linalg.norm(pin.log3(R @ pin.exp3(np.array(c.x0_m[3:])).T)))
    # The two are 0.04 rad apart: reached in a few steps, never swinging through a large angle.
    assert max(angles) <= 0.04 + 1e-9 and angles[-1] < 1e-9


def test_planar_angle_takes_the_short_way_round():
    import dataclasses

    c = dataclasses.replace(CFG.controller, x0_m=(0.5, 0.4, np.pi - 0.05))
    sm = Smoother(c, np.array([0.5, 0.4, -np.pi + 0.05]))
    phis = [sm.step(1e-3).x0[2] for _ in range(200)]
    assert all(abs(abs(p) - np.pi) < 0.06 for p in phis)  # stays near ±π, the short way


def test_a_too_large_x0_step_is_refused_and_the_target_stays():
    sm = Smoother(CFG.controller, np.array([0.4, 0.4]))
    before = sm.target
    far = parse({"x0": [-0.4, 0.4]})
    why = sm.step_error(far, CFG.limits.max_x0_step_m)
    assert why is not None and "at most 0.3 m is allowed in one setpoint" in why
    assert sm.target is before
    assert sm.step_error(parse({"x0": [0.5, 0.5]}), CFG.limits.max_x0_step_m) is None
    assert sm.step_error(parse({"K": 100}), CFG.limits.max_x0_step_m) is None


def test_a_settled_smoother_returns_what_the_full_step_would():
    """Once X0, V0 and the gains have reached their targets, step() returns the active setpoint
    itself: the same values the full step rebuilds, for every task space."""
    from dataclasses import replace

    for m, x_start in ((2, [0.3, 0.2]), (3, [0.3, 0.2, 0.4]), (6, [0.4, 0.0, 0.5, 2.9, -1.2, 0.0])):
        cfg = replace(CFG.controller, x0_m=tuple(x_start), stiffness_n_m=tuple(map(tuple, 300.0 * np.eye(m))),
                      damping_n_s_m=tuple(map(tuple, 20.0 * np.eye(m))),
                      inertia_kg=tuple(map(tuple, np.eye(m))))
        sm = Smoother(cfg, np.array(x_start) + 0.01)
        for _ in range(200):
            sp = sm.step(1e-3)
        assert sm.step(1e-3) is sp  # settled
        t = sm.target
        sm.wrench_target = sm.wrench + 0.0  # a new target array: the full step runs again
        full = sm.step(1e-3)
        assert full is not sp
        for a, b in zip(full, sp):
            np.testing.assert_array_equal(a, b)
        assert full.x0 is t.x0 and full.K is t.K


# --- the fast path: plain JSON shapes checked without numpy give what the general path gives ------
PLAIN = [
    {"x0": [0.5, 0.3]}, {"x0": [0, 0]}, {"v0": [0.0, -0.1]}, {"wrench": [1.5, -2]},
    {"K": 400}, {"K": 400.5}, {"K": 0}, {"K": [400, 200.5]}, {"B": [0, 30]}, {"M": 2}, {"M": [2, 3.0]},
    {"x0": [0.9, -0.9], "v0": [0, 0], "K": [[300, 10], [10, 300]], "B": 20},
]


def _general(msg):
    """The same message with every list a tuple: only the general (numpy) path takes tuples."""
    def tup(v):
        return tuple(tup(x) for x in v) if isinstance(v, list) else v
    return parse_setpoint({k: tup(v) for k, v in msg.items()}, CFG.limits, 2)


@pytest.mark.parametrize("msg", PLAIN, ids=[json.dumps(m) for m in PLAIN])
def test_the_fast_path_gives_the_general_paths_arrays(msg):
    fast, general = parse(msg), _general(msg)
    for name in ("x0", "v0", "K", "B", "M", "wrench"):
        a, b = getattr(fast, name), getattr(general, name)
        if b is None:
            assert a is None
        else:
            assert a.dtype == np.float64 and a.shape == b.shape
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("msg,reason", [
    ({"x0": [0.5, False]}, None),  # a bool is not a plain number: the general path (as before) takes it
    ({"K": -1}, "positive semi-definite"), ({"K": [300, -1]}, "positive semi-definite"),
    ({"K": 5001}, "exceeds the limit 5000 N/m"), ({"B": [1, 501]}, "exceeds the limit 500 N s/m"),
    ({"x0": [0.95, 0.0]}, r"outside the workspace box \[-0.9, -0.9\] .. \[0.9, 0.9\] m"),
])
def test_what_the_fast_path_does_not_take_is_judged_as_before(msg, reason):
    if reason is None:
        np.testing.assert_array_equal(parse(msg).x0, [0.5, 0.0])
    else:
        with pytest.raises(SetpointError, match=reason):
            parse(msg)


@pytest.mark.parametrize("text", [
    '{"x0": [1' + "0" * 400 + ', 0]}', '{"x0": [-1' + "0" * 400 + ', 0]}', '{"K": 1' + "0" * 400 + '}',
    '{"K": [[1' + "0" * 400 + ', 0], [0, 1]]}', '{"posture_stiffness": 1' + "0" * 400 + '}',
])
def test_an_integer_beyond_float_range_is_refused_not_raised(text):
    """A JSON integer too large for a float made numpy raise OverflowError, which is not a
    SetpointError: it would have left the loop's poll. It is refused with a reason."""
    with pytest.raises(SetpointError, match="finite|exceeds the limit"):
        parse_setpoint(text, CFG.limits, 2, 2)


def test_json_nested_too_deeply_is_refused_not_raised():
    """Measured before parsing, without recursion (json.loads raised RecursionError)."""
    with pytest.raises(SetpointError, match="nested 200001 levels deep; at most 32 are allowed"):
        parse('{"x0": ' + "[" * 200_000 + "]" * 200_000 + "}")


def test_step_error_measures_the_position_step():
    sm = Smoother(CFG.controller, np.array([0.4, 0.4]))  # target x0 = the config's (0.45, 0.55)
    ok = SetpointRequest(x0=np.array([0.45 + 0.18, 0.55 + 0.24]))  # 0.3 m exactly
    assert sm.step_error(ok, 0.3) is None
    assert "a step of 0.3 m" in sm.step_error(ok, 0.2999)


def test_an_enable_rebases_bumpless_x0_at_the_measured_pose_gains_from_zero():
    """Smoother.rebase (the enable): X0, active and target, at the measured end-point, V0 = 0,
    the active K and B zero and ramping to the target's at their rates."""
    from hil.config import embedded_default
    from hil.smoother import Smoother

    c = embedded_default().controller
    s = Smoother(c, np.array([0.3, 0.2]))
    s.rebase([0.31, 0.22])
    np.testing.assert_array_equal(s.active.x0, [0.31, 0.22])
    np.testing.assert_array_equal(s.target.x0, [0.31, 0.22])
    assert not s.active.K.any() and not s.active.B.any()
    np.testing.assert_array_equal(s.target.K, c.stiffness_n_m)
    sp = s.step(0.001)
    assert 0 < sp.K[0][0] <= c.max_stiffness_rate_n_m_s * 0.001 + 1e-12
    np.testing.assert_array_equal(sp.x0, [0.31, 0.22])
