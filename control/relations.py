"""Force/displacement K[·], force/velocity B[·] and friction V(ω) relations.

Hogan's K[·] and B[·] need not be linear. A relation here is either a matrix (applied as K @ e) or
any callable mapping an (m,) displacement or velocity error to an (m,) force; the laws accept both
through :func:`apply_relation`. The classes below are deterministic, allocation-light examples:

- :class:`SaturatingSpring`: linear near X0, force magnitude bounded by ``f_max`` (a spring that
  cannot push harder than a limit, e.g. for safe contact);
- :class:`DirectionalStiffness`: stiff along one direction in one sense (pushing into a surface)
  and soft in the other and across it;
- :class:`ViscousCoulombFriction`: joint friction V(ω) = b ω + c tanh(ω / ω_s), for friction
  compensation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Union

import numpy as np

Relation = Union[np.ndarray, Callable[[np.ndarray], np.ndarray]]


def apply_relation(relation: Relation, e: np.ndarray) -> np.ndarray:
    """relation[e]: ``relation @ e`` for a matrix, ``relation(e)`` for a callable, shape (m,).

    (For a plain ndarray ``relation.dot(e)``: the same bits as ``@``, at half the call cost.)"""
    if callable(relation):
        f = np.asarray(relation(e), dtype=float)
        if f.shape != e.shape:
            raise ValueError(
                f"a nonlinear relation must map shape {e.shape} to {e.shape}, "
                f"{relation!r} returned shape {f.shape}"
            )
        return f
    return relation.dot(e) if type(relation) is np.ndarray else relation @ e


def _square(name: str, value, dim: int | None = None) -> np.ndarray:
    a = np.array(value, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite square matrix, got {a.tolist()}")
    if dim is not None and a.shape[0] != dim:
        raise ValueError(f"{name} must be {dim}x{dim}, got shape {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SaturatingSpring:
    """f = f_max tanh(|K e| / f_max) (K e / |K e|): K e for small e, |f| < f_max always.

    K: (m, m) stiffness at X0 [N/m]; f_max: force bound [N] (the Euclidean norm of f).
    """

    K: np.ndarray
    f_max: float

    def __post_init__(self):
        object.__setattr__(self, "K", _square("SaturatingSpring.K", self.K))
        f_max = float(self.f_max)
        if not (math.isfinite(f_max) and f_max > 0):
            raise ValueError(f"SaturatingSpring.f_max must be a positive force in N, got {f_max}")
        object.__setattr__(self, "f_max", f_max)

    def __call__(self, e: np.ndarray) -> np.ndarray:
        f = self.K @ e
        n = math.sqrt(float(f @ f))
        if n < 1e-12 * self.f_max:  # tanh(s)/s → 1: the linear spring, without 0/0
            return f
        return f * (self.f_max * math.tanh(n / self.f_max) / n)


@dataclass(frozen=True, eq=False)
class DirectionalStiffness:
    """Stiffness that depends on the direction of the displacement e = X0 − X.

    Along the unit ``direction`` n, the component s = n'e meets ``k_positive`` when s > 0 and
    ``k_negative`` when s ≤ 0; every direction across n meets ``k_across``:
    f = k_± s n + k_across (e − s n). With n the inward normal of a surface and X0 inside it, a
    large k_positive holds the contact firmly while a small k_negative lets the end-point leave it.
    Stiffnesses in N/m (or N m/rad for angular coordinates).
    """

    direction: np.ndarray
    k_positive: float
    k_negative: float
    k_across: float
    _n: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        n = np.array(self.direction, dtype=float)
        norm = float(np.linalg.norm(n)) if n.ndim == 1 else 0.0
        if n.ndim != 1 or not math.isfinite(norm) or norm == 0.0:
            raise ValueError(f"DirectionalStiffness.direction must be a non-zero vector, got {n}")
        for name in ("k_positive", "k_negative", "k_across"):
            k = float(getattr(self, name))
            if not (math.isfinite(k) and k >= 0):
                raise ValueError(f"DirectionalStiffness.{name} must be a finite value >= 0, got {k}")
            object.__setattr__(self, name, k)
        object.__setattr__(self, "_n", n / norm)

    def __call__(self, e: np.ndarray) -> np.ndarray:
        n = self._n
        s = float(n @ e)
        k = self.k_positive if s > 0 else self.k_negative
        return self.k_across * e + (k - self.k_across) * s * n

    def stiffness(self, e: np.ndarray) -> np.ndarray:
        """The local (tangent) stiffness matrix dF/de at e, (m, m)."""
        n = self._n
        k = self.k_positive if float(n @ e) > 0 else self.k_negative
        return self.k_across * np.eye(n.size) + (k - self.k_across) * np.outer(n, n)


@dataclass(frozen=True, eq=False)
class ViscousCoulombFriction:
    """Joint friction V(ω) = b ω + c tanh(ω / ω_s), each (n,) [N m s/rad, N m, rad/s].

    tanh smooths the Coulomb step over ω_s so that compensating it does not chatter at rest.
    """

    viscous: np.ndarray
    coulomb: np.ndarray
    smoothing: float = 0.01

    def __post_init__(self):
        for name in ("viscous", "coulomb"):
            a = np.array(getattr(self, name), dtype=float).reshape(-1)
            if not (np.all(np.isfinite(a)) and np.all(a >= 0)):
                raise ValueError(f"ViscousCoulombFriction.{name} must be finite values >= 0, got {a}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if self.viscous.shape != self.coulomb.shape:
            raise ValueError(
                f"viscous and coulomb need one value per joint each, got {self.viscous.size} "
                f"and {self.coulomb.size}"
            )
        w = float(self.smoothing)
        if not (math.isfinite(w) and w > 0):
            raise ValueError(f"ViscousCoulombFriction.smoothing must be > 0 rad/s, got {w}")
        object.__setattr__(self, "smoothing", w)

    def __call__(self, dq: np.ndarray) -> np.ndarray:
        return self.viscous * dq + self.coulomb * np.tanh(dq / self.smoothing)
