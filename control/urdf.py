"""Robot models from URDF files: any URDF by path, and the shipped 7-DOF Panda.

The Panda (``control/models/panda.urdf``) is written from Franka's published Denavit–Hartenberg
table and the identified inertial parameters of Gaz et al. (IEEE RA-L 2019); the file cites both.
``example-robot-data`` also has a Panda, but it is not a dependency: the shipped file is used.
"""
from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np
import pinocchio as pin

from control.model import RobotModel, TaskSpace

PANDA_TIP = "panda_link8"  # the flange, 0.107 m past joint 7


def panda_urdf_path() -> Path:
    """Path of the shipped Panda URDF (package data)."""
    return Path(str(resources.files("control") / "models" / "panda.urdf"))


def load_urdf(
    path: str | Path,
    tip_frame: str | None = None,
    task_space: TaskSpace = TaskSpace.SPATIAL,
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    name: str | None = None,
) -> RobotModel:
    """A :class:`RobotModel` from the URDF at ``path`` (fixed base).

    tip_frame: the end-point frame; default the last frame of the kinematic tree (for a serial
    arm, its outermost link). gravity: world-frame [m/s²]. Raises ValueError naming the file and,
    for a bad frame, the frames there are.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"URDF file {str(p)!r} does not exist or is not a file")
    try:
        model = pin.buildModelFromUrdf(str(p))
    except Exception as exc:  # Pinocchio raises ValueError/RuntimeError with a parser message
        raise ValueError(f"cannot build a model from URDF {str(p)!r}: {exc}") from exc
    if model.nv == 0:
        raise ValueError(f"URDF {str(p)!r} has no movable joint")
    g = [float(v) for v in gravity]
    if len(g) != 3 or not all(math.isfinite(v) for v in g):
        raise ValueError(f"gravity must be 3 finite values in m/s², got {list(gravity)}")
    model.gravity = pin.Motion(np.array(g), np.zeros(3))
    if tip_frame is None:
        tip_frame = model.frames[len(model.frames) - 1].name
    return RobotModel(model, tip_frame, task_space, name=name or model.name or p.stem)


def panda(
    task_space: TaskSpace = TaskSpace.SPATIAL,
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    tip_frame: str = PANDA_TIP,
) -> RobotModel:
    """The 7-DOF Franka Emika Panda arm without hand, end-point at the flange."""
    return load_urdf(panda_urdf_path(), tip_frame, task_space, gravity, name="panda")


# A comfortable, non-singular configuration inside the Panda's joint limits [rad].
PANDA_READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
