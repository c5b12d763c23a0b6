"""Which stiffness and damping the sampled loop can render (DESIGN.md §11; docs/safety.md).

The law is continuous (Hogan's F = K[X0 − X] + B[V0 − V]), the loop is not: it samples the
state every T = 1/rate, holds the torque for a period, and the torque of a sample reaches the arm
up to one period later (a SYNC-driven cycle sends it within the period; an MIT motor's reply
holds the state from before the previous command). Modelled per direction with the apparent
mass m along it (Hogan's mobility W = J I⁻¹ J', m = 1/(u' W u)), a force held over each period
and a delay of one full period, with k = K T²/m and b = B T/m the closed loop's characteristic
polynomial is

    z³ − 2 z² + (1 + b + k/2) z + (k/2 − b)

and by Jury's test it is stable exactly when

    k > 0   and   (b − k/2)² < b − 3k/2            (so 0 < b < 1, and b > 3k/2 for small gains).

Damping alone: B < m/T. A spring needs damping: B > 3 K T / 2 for small gains (Colgate and
Schenkel's B > K T / 2 without the delay). A margin g scales the loop gain: (g k, g b) must be
stable, which covers an arm g times lighter than modelled.

Which mass: the lightest the arm has anywhere in its joint range, per task axis, not the one at
the current pose. The arm moves while a gain is in force, and a gain accepted at a heavy pose
would chatter when the arm reached a light one; the joint-range bound needs no re-check as it
moves. Per axis, the bound is a diagonal D with D ≽ W(q) at every sampled q (a symmetric matrix
is at most its diagonal of absolute row sums: D − W is diagonally dominant), so along every
direction the model is at least as light as the arm. Lighter is worse here (the stable region is
star-shaped about 0 in (k, b)), so D stands for every pose.

For matrices the check is the closed loop itself: the spectral radius of the (3m × 3m) update
of [X, V, F] with the force of the previous sample, W = g D, for the given K and B.

The inertia law's F/T loop (:class:`ForceLoopCheck`). Eq. 15 feeds the measured F_int back
through I J⁺ M⁻¹ F − J' F. Against a rigid contact the arm does not move, so the contact force
over a period is the static balance of the torque held over it: with μ = u' J J⁺ M⁻¹ u / u' W u
along the contact's direction u, the force sampled two periods later is (1 − μ) times the one
sampled now, plus the spring's constant share. The loop is z² = 1 − μ (z^(d+1) with d cycles of
delay; ZOH adds nothing, the force is constant over a held period): it converges exactly when
0 < μ < 2, at the rate √|1 − μ| a cycle, whatever the rate. μ is made of the law's own numbers
(its model's I, J, the damped inverse and the commanded M), not of the arm's true inertia, so
the margin is not the mass margin above but one on the loop gain: |1 − μ| < 1/g_F. It is checked
at the arm's pose: the arm's heaviest apparent mass over a joint range is unbounded at a
stretched-out pose (118 kg with the damped inverse on the embedded arm), so a joint-range bound
would refuse every M.

The posture of a redundant arm (:class:`PostureCheck`). Its torque N'(k (q_d − q) − d ω), with
the dynamically consistent N' (control/posture.py), accelerates the joints by Y_N τ,
Y_N = I⁻¹ N' = I⁻¹ − I⁻¹ J' (J I⁻¹ J')⁻¹ J I⁻¹: symmetric, positive semi-definite, zero along
the task's directions (the posture does not move the end-point, the task's force does not move
the null space). With scalar gains k 1 and d 1 the sampled loop decouples along Y_N's eigenvectors
into the scalar loop above with mass 1/w per eigenvalue w > 0: the same region, with k T² w and
d T w. Lighter is worse again, and Y_N ≼ I⁻¹ is bounded over any joint range, so the bound is the
largest eigenvalue over the joint range, with the K, B margin (an arm that much lighter).

Pure functions on numpy: no bus, clock or I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from control.inertia_shaping import DEFAULT_POLICY, InverseMode, InversePolicy, damped_inverse
from control.mobility import endpoint_mobility
from control.model import RobotModel

DELAY_CYCLES = 1  # the torque computed from a sample reaches the arm one period later (module doc)


def closed_loop_update(W: np.ndarray, K: np.ndarray, B: np.ndarray, period_s: float,
                       delay_cycles: int = DELAY_CYCLES) -> np.ndarray:
    """The cycle-to-cycle update of the sampled impedance loop on a free mass of mobility W.

    State [x, v] (delay 0) or [x, v, F] (delay 1: F is the force being held, computed from the
    previous sample). The force F = −K x − B v is held over the period: x+ = x + T v + T²/2 W F,
    v+ = v + T W F."""
    W, K, B = (np.asarray(a, dtype=float) for a in (W, K, B))
    n = W.shape[0]
    T = float(period_s)
    eye, zero = np.eye(n), np.zeros((n, n))
    Ad = np.block([[eye, T * eye], [zero, eye]])
    Bd = np.vstack([0.5 * T * T * W, T * W])
    C = -np.hstack([K, B])
    if delay_cycles == 0:
        return Ad + Bd @ C
    if delay_cycles == 1:
        return np.block([[Ad, Bd], [C, zero]])
    raise ValueError(f"delay_cycles must be 0 or 1, got {delay_cycles}")


def spectral_radius(A: np.ndarray) -> float:
    """Largest |eigenvalue|: the loop is stable when it is below 1."""
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def scalar_stable(k: float, b: float, delay_cycles: int = DELAY_CYCLES) -> bool:
    """Jury's test on the normalised gains k = K T²/m, b = B T/m (module doc)."""
    if delay_cycles == 0:  # z² − (2 − k/2 − b) z + (1 − b + k/2)
        return k > 0 and k / 2 < b < 2
    return k > 0 and (b - k / 2) ** 2 < b - 1.5 * k


def damping_max(mass_kg: float, period_s: float, margin: float, delay_cycles: int = DELAY_CYCLES) -> float:
    """The largest damping [N s/m] a pure damper renders stably on ``mass_kg`` with the margin."""
    return (1.0 if delay_cycles else 2.0) * mass_kg / (margin * period_s)


def damping_min(stiffness: float, period_s: float, delay_cycles: int = DELAY_CYCLES) -> float:
    """The small-gain floor on damping for a stiffness [N/m]: 3 K T / 2 (K T / 2 without delay).

    The floor of the exact region, b > 3k/2 + (b − k/2)², is slightly higher; ``GainCheck``
    decides on the exact region and quotes this figure."""
    return (1.5 if delay_cycles else 0.5) * stiffness * period_s


def mobility_bound(model: RobotModel, q_min: np.ndarray, q_max: np.ndarray, samples: int = 2048,
                   seed: int = 0, poses: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
    """A diagonal D ≽ W(q) for the sampled q in the joint box (and ``poses``), and the q where
    each axis was lightest. Deterministic for a seed. Infinite limits are taken as ±π."""
    lo = np.where(np.isfinite(q_min), q_min, -math.pi)
    hi = np.where(np.isfinite(q_max), q_max, math.pi)
    rng = np.random.default_rng(seed)
    qs = [np.asarray(p, dtype=float) for p in poses] + list(lo + (hi - lo) * rng.random((samples, lo.size)))
    best = None
    where = None
    for q in qs:
        W = endpoint_mobility(model, q)
        d = np.sum(np.abs(W), axis=1)
        if best is None:
            best, where = d.copy(), np.tile(q, (d.size, 1))
            continue
        worse = d > best
        best[worse] = d[worse]
        where[worse] = q
    return np.diag(best), where


@dataclass(frozen=True)
class GainCheck:
    """What the loop at ``rate_hz`` can render on an arm whose mobility is at most ``W_bound``.

    ``problem(K, B)`` is None for gains the loop renders stably with ``margin``, else a sentence
    naming the gain, the bound and the rate."""

    W_bound: np.ndarray        # diagonal (m, m) [1/kg or 1/(kg m²)]: see mobility_bound
    rate_hz: float
    margin: float = 2.0
    delay_cycles: int = DELAY_CYCLES
    force_loop: "ForceLoopCheck | None" = None  # the inertia law's M against its F/T loop
    posture: "PostureCheck | None" = None  # a redundant arm's null-space posture gains

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def lightest_kg(self) -> np.ndarray:
        """Per task axis, the lightest apparent mass [kg, or kg m² for rotations] of the bound."""
        d = np.diag(self.W_bound)
        return np.where(d > 0, 1.0 / np.maximum(d, np.finfo(float).tiny), np.inf)

    def damping_max(self) -> np.ndarray:
        """Per axis, the largest damping a pure damper renders with the margin."""
        return damping_max(self.lightest_kg, self.period_s, self.margin, self.delay_cycles)

    def radius(self, K: np.ndarray, B: np.ndarray) -> float:
        """The spectral radius of the closed loop with the margin (stable below 1). Where K has a
        null space (K = 0: a damper alone), the positions along it are neutral, not growing
        (eigenvalue 1: nothing pulls them, so nothing vibrates): the radius is the rest's."""
        K, B = np.asarray(K, dtype=float), np.asarray(B, dtype=float)
        A = closed_loop_update(self.margin * self.W_bound, K, B, self.period_s, self.delay_cycles)
        rho = spectral_radius(A)
        if rho < 1.0:
            return rho  # (K's null space, if any, would have made it 1: nothing to set aside)
        Ks = 0.5 * (K + K.T)
        w, V = np.linalg.eigh(Ks)
        null = np.abs(w) <= 1e-12 * max(float(np.max(np.abs(w))), 1.0)
        if not null.any() or np.count_nonzero(K - Ks):
            return rho
        # x = Q ξ + N η (Q: K's range, N: its null space): η feeds nothing back, so it is an
        # eigenvalue-1 block of its own; the rest is the update of [ξ, v, (F)].
        n = K.shape[0]
        Q = V[:, ~null]
        keep = np.vstack([np.hstack([Q.T, np.zeros((Q.shape[1], A.shape[0] - n))]),
                          np.hstack([np.zeros((A.shape[0] - n, n)), np.eye(A.shape[0] - n)])])
        lift = keep.T  # (the reduced coordinates back to [x, v, F]: x = Q ξ)
        return spectral_radius(keep @ A @ lift)

    def problem(self, K: np.ndarray, B: np.ndarray, what: str = "") -> str | None:
        K, B = np.asarray(K, dtype=float), np.asarray(B, dtype=float)
        # The small-gain floor, B > 3 K T / 2, does not depend on the mass, so it must hold along
        # every direction whatever the arm's W: on the eigenvalues when K or B is coupled (on the
        # bound's diagonal alone, K = diag(1, 125) with B = [[1, .5], [.5, 1]] at 250 Hz passed and
        # grew at some poses, 1.00003 a cycle; hypothesis found it).
        coupled = bool(np.count_nonzero(B - np.diag(np.diag(B))) or np.count_nonzero(K - np.diag(np.diag(K))))
        b_low = float(np.linalg.eigvalsh(0.5 * (B + B.T))[0])
        k_high = float(np.linalg.eigvalsh(0.5 * (K + K.T))[-1])
        floor = float(damping_min(k_high, self.period_s, self.delay_cycles))
        if self.radius(K, B) < 1.0 and (b_low > floor or not coupled):
            return None
        if coupled and not b_low > floor:
            where = f"{what} " if what else ""
            return (f"{where}damping's smallest eigenvalue {b_low:.4g} is too low for stiffness's largest eigenvalue "
                    f"{k_high:.4g}: a sampled spring at {self.rate_hz:g} Hz needs B > {floor:.4g} (3 K T / 2) "
                    "along every direction (docs/safety.md)")
        rate = f"{self.rate_hz:g} Hz"
        basis = (f"(the arm's lightest apparent mass {self._mass_text()}, a {self.delay_cycles}-cycle delay, "
                 f"gain margin {self.margin:g}; docs/safety.md)")
        where = f"{what} " if what else ""
        b_max = self.damping_max()
        b_diag = np.diag(B)
        over = np.flatnonzero(b_diag >= b_max)
        if over.size:
            i = int(over[0])
            return (f"{where}damping B[{i}][{i}] = {b_diag[i]:g} exceeds {b_max[i]:.4g}, the largest the loop "
                    f"renders stably at {rate} {basis}")
        k_diag = np.diag(K)
        floor = damping_min(k_diag, self.period_s, self.delay_cycles)
        under = np.flatnonzero(b_diag <= floor)
        if under.size:
            i = int(under[0])
            return (f"{where}damping B[{i}][{i}] = {b_diag[i]:g} is too low for stiffness K[{i}][{i}] = {k_diag[i]:g}: "
                    f"a sampled spring at {rate} needs B > {floor[i]:.4g} (3 K T / 2) {basis}")
        return (f"{where}K and B together are not rendered stably at {rate}: the sampled loop's spectral radius is "
                f"{self.radius(K, B):.4f} (stable below 1) {basis}; lower K, or bring B between "
                f"{np.max(floor):.4g} and {np.min(b_max):.4g}")

    def for_inertia(self, M: np.ndarray) -> "GainCheck":
        """The check for the inertia-shaping law, whose K and B act on the commanded inertia M
        (M dV/dt = K[X0 − X] + B[V0 − V] + F_int), not on the arm's: M's own bound, the same
        rate and margin. (Whether the law's F/T loop converges with M is ``force_loop``'s
        question, not this one's: docs/safety.md.)"""
        Winv = np.linalg.inv(np.asarray(M, dtype=float))
        return GainCheck(np.diag(np.sum(np.abs(0.5 * (Winv + Winv.T)), axis=1)), self.rate_hz, self.margin,
                         self.delay_cycles)

    def _mass_text(self) -> str:
        m = self.lightest_kg
        return "[" + ", ".join(f"{v:.3g}" for v in m) + "]" if m.size > 1 else f"{m[0]:.3g}"


class ForceLoop(NamedTuple):
    """The inertia law's F/T loop against a rigid contact at one pose (module doc).

    gain: the largest |1 − μ| over contact directions (and over a contact in every direction at
    once, the eigenvalues of 1 − W⁻¹ J J⁺ M⁻¹); direction: the unit u where it is reached (None
    when the contact in every direction is worse); mass_kg: the law's apparent mass Λ along u
    (u' J J⁺ u / u' W u: the arm's 1/(u' W u) where the inverse is exact); mass_range_kg: the
    lightest and heaviest such Λ at the pose."""

    gain: float
    direction: np.ndarray | None
    mass_kg: float
    mass_range_kg: tuple[float, float]


def _sym_inverse_sqrt(W: np.ndarray) -> np.ndarray:
    """L⁻¹ with W = L L' (W symmetric positive definite; an exactly singular W is nudged by
    1e-12 of its trace: its null directions have μ = 0/0, and J J⁺ vanishes there too)."""
    try:
        return np.linalg.inv(np.linalg.cholesky(W))
    except np.linalg.LinAlgError:
        return np.linalg.inv(np.linalg.cholesky(W + 1e-12 * max(np.trace(W), 1e-300) * np.eye(len(W))))


def force_loop_steps(model: RobotModel, q: np.ndarray, M: np.ndarray, policy: InversePolicy = DEFAULT_POLICY):
    """:func:`force_loop` in parts: a generator that yields None after each of its
    ``FORCE_LOOP_STEPS`` - 1 first parts and returns (StopIteration's value) the ForceLoop, or None
    where the law uses no force feedback. A loop that re-checks M as the arm moves advances it one
    part a cycle, so that no cycle carries the whole computation (docs/safety.md). q and M are
    taken as given at the first part: pass arrays nobody changes meanwhile."""
    q = np.asarray(q, dtype=float)
    M = np.asarray(M, dtype=float)
    J = model.kinematics(q, np.zeros(model.nv)).J
    Jp, _lam2, _smin, mode = damped_inverse(J, policy)
    if mode is InverseMode.STIFFNESS:
        return None
    yield None
    W = J @ np.linalg.solve(model.mass_matrix(q), J.T)  # (control.mobility.endpoint_mobility's steps)
    W = 0.5 * (W + W.T)
    yield None
    P = J @ Jp  # J J⁺: 1 for an exact (or Moore-Penrose) inverse, below 1 where damped
    C = P @ np.linalg.inv(M)
    Li = _sym_inverse_sqrt(W)
    yield None
    # μ(u) = u' C u / u' W u: with u = L⁻ᵀ v, the eigenvalues of L⁻¹ sym(C) L⁻ᵀ
    mu, V = np.linalg.eigh(Li @ (0.5 * (C + C.T)) @ Li.T)
    i = int(np.argmax(np.abs(1.0 - mu)))
    u = Li.T @ V[:, i]
    u /= np.linalg.norm(u)
    gain = float(abs(1.0 - mu[i]))
    yield None
    every = float(np.max(np.abs(1.0 - np.linalg.eigvals(np.linalg.solve(W, C)))))
    yield None
    lam = np.linalg.eigvalsh(Li @ (0.5 * (P + P.T)) @ Li.T)  # the same for M = 1: Λ
    mass = float(u @ P @ u / (u @ W @ u))
    if every > gain:
        return ForceLoop(every, None, mass, (float(lam[0]), float(lam[-1])))
    return ForceLoop(gain, u, mass, (float(lam[0]), float(lam[-1])))


FORCE_LOOP_STEPS = 6  # the parts of force_loop_steps: the cycles a re-check spread one a cycle takes


def force_loop(model: RobotModel, q: np.ndarray, M: np.ndarray,
               policy: InversePolicy = DEFAULT_POLICY) -> ForceLoop | None:
    """The F/T loop of eq. 15 with inertia M at q (module doc), or None where the law uses no
    force feedback (``Fallback.STIFFNESS`` near a singularity). (force_loop_steps, run whole.)"""
    steps = force_loop_steps(model, q, M, policy)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


@dataclass(frozen=True, eq=False)
class ForceLoopCheck:
    """Whether the inertia law's F/T loop converges with M at a pose, with ``margin`` on the
    loop gain: |1 − μ| < 1 / margin (module doc). ``pose``: where the check is made when no pose
    is given (the config's start pose)."""

    model: RobotModel
    pose: np.ndarray
    rate_hz: float
    margin: float = 1.25
    policy: InversePolicy = DEFAULT_POLICY

    def __deepcopy__(self, memo) -> "ForceLoopCheck":
        return self  # (a value, never changed: a copied safety stage shares it and its model)

    @property
    def gain_max(self) -> float:
        """The largest F/T loop gain |1 − μ| accepted."""
        return 1.0 / self.margin

    def inertia_range_kg(self, mass_range_kg: tuple[float, float]) -> tuple[float, float]:
        """For M = m 1: the m the check accepts, given the law's lightest and heaviest apparent
        mass at the pose (open interval)."""
        g = self.gain_max
        lo, hi = mass_range_kg
        return hi / (1.0 + g), (lo / (1.0 - g) if g < 1.0 else math.inf)

    def problem(self, M: np.ndarray, q: np.ndarray | None = None, what: str = "") -> str | None:
        """None when the F/T loop with M converges with the margin at q (default: ``pose``), else
        a sentence naming the gain, its bound and the rate."""
        M = np.asarray(M, dtype=float)
        return self.verdict(force_loop(self.model, self.pose if q is None else q, M, self.policy), M, what)

    def steps(self, M: np.ndarray, q: np.ndarray):
        """:meth:`problem` at q in FORCE_LOOP_STEPS parts (:func:`force_loop_steps`; its result
        goes to :meth:`verdict`)."""
        return force_loop_steps(self.model, q, M, self.policy)

    def verdict(self, loop: ForceLoop | None, M: np.ndarray, what: str = "",
                where: str = "the arm's pose") -> str | None:
        """:meth:`problem`'s answer for the F/T loop ``loop`` of M (None: no force feedback there)."""
        if loop is None or loop.gain < self.gain_max:
            return None
        M = np.asarray(M, dtype=float)
        head = f"{what} " if what else ""
        along = ("against a contact in every direction at once" if loop.direction is None else
                 "along u = [" + ", ".join(f"{v:.3g}" for v in loop.direction) + "]")
        lo, hi = self.inertia_range_kg(loop.mass_range_kg)
        allowed = (f"M = m 1 needs {lo:.3g} < m < {hi:.3g} kg at this pose" if lo < hi else
                   f"no M = m 1 passes at this pose (the heaviest direction needs m > {lo:.3g} kg, the lightest "
                   f"m < {hi:.3g} kg)")
        return (f"{head}inertia M = {M.tolist()}: the F/T loop's gain |1 - Λ M⁻¹| is {loop.gain:.3g} {along} at "
                f"{where} (apparent mass Λ = {loop.mass_kg:.3g} kg there); the loop at {self.rate_hz:g} Hz, "
                f"with its one-cycle delay, converges against a rigid contact only below 1, and with "
                f"force_loop_margin {self.margin:g} the gain must stay below {self.gain_max:.3g}: {allowed} "
                "(docs/safety.md)")


def null_space_mobility(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """Y_N = I⁻¹ N' at q (n, n), symmetric: the joint acceleration per unit of posture torque
    (module doc)."""
    q = np.asarray(q, dtype=float)
    I = model.mass_matrix(q)
    J = model.kinematics(q, np.zeros(model.nv)).J
    X = np.linalg.solve(I, J.T)  # I⁻¹ J'
    Y = np.linalg.inv(I) - X @ np.linalg.solve(J @ X, X.T)
    return 0.5 * (Y + Y.T)


def null_space_mobility_bound(model: RobotModel, q_min: np.ndarray, q_max: np.ndarray, samples: int = 2048,
                              seed: int = 0, poses: tuple = ()) -> tuple[float, np.ndarray]:
    """The largest eigenvalue of Y_N [1/(kg m²)] over the sampled q of the joint box (and
    ``poses``), and the q where it was reached. Deterministic for a seed; infinite limits as ±π."""
    lo = np.where(np.isfinite(q_min), q_min, -math.pi)
    hi = np.where(np.isfinite(q_max), q_max, math.pi)
    rng = np.random.default_rng(seed)
    best, where = 0.0, None
    for q in [np.asarray(p, dtype=float) for p in poses] + list(lo + (hi - lo) * rng.random((samples, lo.size))):
        w = float(np.linalg.eigvalsh(null_space_mobility(model, q))[-1])
        if where is None or w > best:
            best, where = w, q
    return best, where


@dataclass(frozen=True)
class PostureCheck:
    """What posture gains (k [N m/rad], d [N m s/rad]) the loop at ``rate_hz`` renders in the null
    space of an arm whose null-space mobility is at most ``w_max`` (module doc), with ``margin``."""

    w_max: float  # [1/(kg m²)]: see null_space_mobility_bound
    rate_hz: float
    margin: float = 2.0
    delay_cycles: int = DELAY_CYCLES

    @property
    def lightest_kg_m2(self) -> float:
        """The lightest null-space inertia of the bound [kg m²]."""
        return 1.0 / self.w_max if self.w_max > 0 else math.inf

    def damping_max(self) -> float:
        """The largest posture damping alone the loop renders, with the margin [N m s/rad]."""
        return damping_max(self.lightest_kg_m2, 1.0 / self.rate_hz, self.margin, self.delay_cycles)

    def problem(self, k: float, d: float, what: str = "") -> str | None:
        """None for a posture the loop renders stably with the margin (off, k = d = 0, included),
        else a sentence naming the gain, the bound and the rate."""
        T = 1.0 / self.rate_hz
        gw = self.margin * self.w_max * T
        if k == 0.0 and (d == 0.0 or d * gw < (1.0 if self.delay_cycles else 2.0)):
            return None  # off, or a damper alone (the posture's positions are neutral)
        if k > 0.0 and scalar_stable(k * T * gw, d * gw, self.delay_cycles):
            return None
        where = f"{what} " if what else ""
        basis = (f"(the arm's lightest null-space inertia {self.lightest_kg_m2:.3g} kg m² over the joint range, a "
                 f"{self.delay_cycles}-cycle delay, gain margin {self.margin:g}; docs/safety.md)")
        if d >= self.damping_max():
            return (f"{where}posture_damping = {d:g} exceeds {self.damping_max():.4g} N m s/rad, the largest the loop "
                    f"renders in the null space at {self.rate_hz:g} Hz {basis}")
        floor = damping_min(k, T, self.delay_cycles)
        return (f"{where}posture_damping = {d:g} is too low for posture_stiffness = {k:g}: at {self.rate_hz:g} Hz the "
                f"null-space posture needs a damping above {floor:.4g} (3 k T / 2, more as k grows) and below "
                f"{self.damping_max():.4g} N m s/rad {basis}")
