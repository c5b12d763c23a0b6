"""Hypothesis: random configurations, velocities, gains and forces never give non-finite torques,
for both laws, on square, redundant, under-actuated and spatial models, near singularities too."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from control import (
    PANDA_READY, Fallback, InversePolicy, Setpoint, TaskSpace, inertia_shaping, panda,
    planar_chain, stiffness_damping,
)

MODELS = {
    "2-link xy": planar_chain([0.5, 0.4], [2.0, 1.5]),
    "2-link xyphi": planar_chain([0.5, 0.4], task_space=TaskSpace.XYPHI),
    "3-link xy": planar_chain([0.4, 0.3, 0.25], density=3.0),
    "3-link xyphi": planar_chain([0.4, 0.3, 0.25], task_space=TaskSpace.XYPHI),
    "panda spatial": panda(TaskSpace.SPATIAL),
}
POLICIES = [InversePolicy(), InversePolicy(fallback=Fallback.STIFFNESS),
            InversePolicy(sigma_threshold=0.2, max_damping=0.01, null_damping=0.0)]

finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def scenario(draw, name):
    model = MODELS[name]
    n, m = model.nv, model.task_dim
    if n == 7:
        q = np.array(PANDA_READY) + draw(arrays(float, 7, elements=st.floats(-2.5, 2.5, **finite)))
    else:
        q = draw(arrays(float, n, elements=st.floats(-4.0, 4.0, **finite)))
        if draw(st.booleans()):  # elbow straight or folded: exactly or nearly singular
            q[1:] = draw(st.sampled_from([0.0, 1e-9, 1e-4, np.pi, -np.pi + 1e-7]))
    dq = draw(arrays(float, n, elements=st.floats(-20.0, 20.0, **finite)))
    gains = st.floats(0.0, 1e4, **finite)
    K = np.diag(draw(arrays(float, m, elements=gains)))
    R = draw(arrays(float, (m, m), elements=st.floats(-1.0, 1.0, **finite)))
    K = K + 100.0 * R @ R.T  # symmetric PSD, possibly singular
    B = np.diag(draw(arrays(float, m, elements=st.floats(0.0, 500.0, **finite))))
    M = np.diag(draw(arrays(float, m, elements=st.floats(1e-3, 50.0, **finite))))
    x0 = model.endpoint(q) + draw(arrays(float, m, elements=st.floats(-2.0, 2.0, **finite)))
    v0 = draw(arrays(float, m, elements=st.floats(-5.0, 5.0, **finite)))
    f = draw(arrays(float, m, elements=st.floats(-200.0, 200.0, **finite)))
    policy = draw(st.sampled_from(POLICIES))
    return model, q, dq, Setpoint(x0, v0, K, B, M), f, policy


@pytest.mark.parametrize("name", MODELS)
def test_laws_never_give_non_finite_torques(name):
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(scenario(name))
    def check(case):
        model, q, dq, sp, f, policy = case
        t = inertia_shaping(model, q, dq, sp, f, policy=policy)
        assert t.tau.shape == (model.nv,) and np.all(np.isfinite(t.tau))
        assert np.isfinite(t.sigma_min) and t.damping >= 0.0
        s = stiffness_damping(model, q, dq, sp)
        assert np.all(np.isfinite(s.tau))

    check()
