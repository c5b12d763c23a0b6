"""What the drives and the F/T sensor measure: encoder quantisation, a velocity estimate, F/T
noise, bias and saturation. Deterministic: every random draw comes from one seeded generator.

Encoders: with ``encoder_counts_per_rev`` set, a joint angle is the nearest whole count,
2π / counts_per_rev [rad] a count, and velocity is *estimated* as a drive does — the backward
difference of counted positions over the sample period, optionally through a first-order low
pass at ``velocity_filter_hz``. Without it (the default) position and velocity are exact.

F/T: the sensor adds a constant bias and Gaussian noise (standard deviations in N and N m) and
saturates at its range (the DBC's: ±327.67 N, ±32.767 N m): a clamped reading has status
SATURATED. A reading it cannot make (NaN) is sent as status FAULT with zero values — a fixed-point
frame cannot carry NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.protocol import FtStatus

FORCE_RANGE_N = 327.67
TORQUE_RANGE_NM = 32.767


@dataclass(frozen=True)
class SensorSpec:
    """Sensor models (module doc). Defaults: ideal sensors."""

    encoder_counts_per_rev: int | None = None
    velocity_filter_hz: float | None = None
    ft_noise_force_n: float = 0.0
    ft_noise_torque_nm: float = 0.0
    ft_bias_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ft_bias_torque_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0

    def __post_init__(self):
        if self.encoder_counts_per_rev is not None and self.encoder_counts_per_rev < 1:
            raise ValueError(f"encoder_counts_per_rev must be >= 1, got {self.encoder_counts_per_rev}")
        if self.velocity_filter_hz is not None and not self.velocity_filter_hz > 0:
            raise ValueError(f"velocity_filter_hz must be > 0, got {self.velocity_filter_hz}")
        if self.ft_noise_force_n < 0 or self.ft_noise_torque_nm < 0:
            raise ValueError("F/T noise standard deviations must be >= 0")


class JointSensors:
    """Encoders and velocity estimates of every joint."""

    def __init__(self, spec: SensorSpec, n_joints: int):
        self.spec = spec
        cpr = spec.encoder_counts_per_rev
        self._step = None if cpr is None else 2.0 * math.pi / cpr
        self._q_prev: np.ndarray | None = None
        self._v = np.zeros(n_joints)

    def quantise(self, q: np.ndarray) -> np.ndarray:
        if self._step is None:
            return q.copy()
        return np.round(q / self._step) * self._step

    def measure(self, q: np.ndarray, dq: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(measured position [rad], velocity [rad/s]) after a sample period ``dt`` [s]."""
        qm = self.quantise(q)
        if self._step is None:
            return qm, dq.copy()
        if self._q_prev is None or dt <= 0:
            v = np.zeros_like(qm)
        else:
            v = (qm - self._q_prev) / dt
        self._q_prev = qm
        fc = self.spec.velocity_filter_hz
        if fc is not None and dt > 0:
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * fc))
            self._v = self._v + alpha * (v - self._v)
            v = self._v.copy()
        return qm, v


class FtSensor:
    """The F/T sensor's reading of the true interface force."""

    def __init__(self, spec: SensorSpec):
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self._bias = np.array(spec.ft_bias_force_n + spec.ft_bias_torque_nm, dtype=float)
        self._sigma = np.array([spec.ft_noise_force_n] * 3 + [spec.ft_noise_torque_nm] * 3)
        self._range = np.array([FORCE_RANGE_N] * 3 + [TORQUE_RANGE_NM] * 3)
        self._noisy = bool(self._sigma.any())
        self._bias_list = self._bias.tolist()
        self._range_list = self._range.tolist()

    def _measure_quiet(self, force_n, torque_nm) -> tuple[np.ndarray, FtStatus]:
        """:meth:`measure` without noise or an injected fault, on six floats instead of a dozen
        numpy calls on (6,) arrays: the same operations in the same order, the same bits."""
        true = np.concatenate((force_n, torque_nm)).tolist()
        reading = [(v + b) + 0.0 for v, b in zip(true, self._bias_list)]  # true + bias + noise (0.0)
        clipped = []
        saturated = False
        for v, r in zip(reading, self._range_list):
            if not math.isfinite(v):
                return np.zeros(6), FtStatus.FAULT
            if abs(v) >= r:
                saturated = True
            clipped.append(-r if v < -r else r if v > r else v)  # min(max(v, -r), r) without two calls
        return np.array(clipped), FtStatus.SATURATED if saturated else FtStatus.OK

    def measure(self, force_n: np.ndarray, torque_nm: np.ndarray, fault: str | None = None
                ) -> tuple[np.ndarray, FtStatus]:
        """(reading (6,) [N, N m], status). fault: None, ``"nan"`` or ``"saturate"`` (injected)."""
        if fault is None and not self._noisy:
            return self._measure_quiet(force_n, torque_nm)
        true = np.concatenate((force_n, torque_nm))
        noise = self.rng.standard_normal(6) * self._sigma if self._sigma.any() else 0.0
        reading = true + self._bias + noise
        if fault == "nan":
            reading = np.full(6, np.nan)
        elif fault == "saturate":
            reading = np.where(reading >= 0, self._range, -self._range)
        if not np.all(np.isfinite(reading)):
            return np.zeros(6), FtStatus.FAULT
        clipped = np.clip(reading, -self._range, self._range)
        status = FtStatus.SATURATED if np.any(np.abs(reading) >= self._range) else FtStatus.OK
        return clipped, status
