"""The arm behind the simulated drives of several buses: one plant, stepped on a given clock.

The drive twins (:mod:`sim_target.mit_drive`, :mod:`sim_target.odrive_drive`) each own some
joints of one arm. :class:`TwinArm` holds the :class:`~sim_target.plant.Plant` and steps it in
fixed steps of ``dt_s`` up to the time a twin asks for (:meth:`advance_to`), with every joint's
torque from the twin that drives it, evaluated at each step (so a drive's own PD, if a command
asked for one, acts on the state as it moves). Nothing sleeps: time is whatever the caller's
clock says, so the twins run in-process in tests and behind a bus later. A joint whose drive
applies no torque because it is not enabled is held by its brake, as on a real arm (and as
:class:`~sim_target.target.SimTarget` does), unless ``brakes`` is False.
"""
from __future__ import annotations

import numpy as np

from sim_target.plant import Plant


class TwinArm:
    """``plant`` stepped every ``dt_s`` [s]; twins register with :meth:`attach`."""

    def __init__(self, plant: Plant, dt_s: float = 0.0005, brakes: bool = True):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.plant = plant
        self.dt_s = dt_s
        self.brakes = brakes
        self.n = plant.q.shape[0]
        self.t = plant.t
        self._twins: list = []
        self._owner: dict[int, object] = {}

    def attach(self, twin, joint_indices) -> None:
        """``twin`` drives the arm's joints ``joint_indices`` (0-based): it answers
        ``joint_torques(q, dq, out)`` (adds its joints' torques [N m] into ``out``) and
        ``held(k)`` (joint k is braked)."""
        for k in joint_indices:
            if not 0 <= k < self.n:
                raise ValueError(f"joint index {k} is not a joint of this {self.n}-joint arm")
            if k in self._owner:
                raise ValueError(f"joint index {k} already has a drive")
            self._owner[k] = twin
        self._twins.append(twin)

    @property
    def q(self) -> np.ndarray:
        return self.plant.q

    @property
    def dq(self) -> np.ndarray:
        return self.plant.dq

    def advance_to(self, t_s: float) -> None:
        """Step the plant in whole steps of ``dt_s`` while one fits before ``t_s``."""
        while self.t + self.dt_s <= t_s + 1e-12:
            p = self.plant
            tau = np.zeros(self.n)
            for tw in self._twins:
                tw.joint_torques(p.q, p.dq, tau)
            held = [self.brakes and (k not in self._owner or self._owner[k].held(k)) for k in range(self.n)]
            q_before = p.q.copy()
            p.step(tau, self.dt_s)
            if any(held):
                mask = np.array(held)
                p.q = np.where(mask, q_before, p.q)
                p.dq = np.where(mask, 0.0, p.dq)
            self.t += self.dt_s
