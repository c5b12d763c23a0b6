"""The arms ``hil sim --model`` knows, built with :func:`control.model.planar_chain`.

- ``planar2``: the paper's 2-link arm as in ``hil/configs/embedded-sim.toml`` — uniform rods
  0.5 m and 0.4 m, 2.0 kg and 1.5 kg.
- ``planar3``: three uniform rods 0.4, 0.35, 0.25 m of linear density 3 kg/m (the
  :func:`~control.model.planar_chain` convention), unless ``links``/``density`` say otherwise.

gravity: ``vertical`` (the arm moves in a vertical plane, g along −y), ``horizontal`` (a
SCARA-like arm, g along −z, no load on the joints) or ``none``.
"""
from __future__ import annotations

from typing import Sequence

from control.model import RobotModel, planar_chain

MODELS = ("planar2", "planar3")
GRAVITY = {"vertical": (0.0, -9.81, 0.0), "horizontal": (0.0, 0.0, -9.81), "none": (0.0, 0.0, 0.0)}
_DEFAULTS = {
    "planar2": {"links": (0.5, 0.4), "masses": (2.0, 1.5)},
    "planar3": {"links": (0.4, 0.35, 0.25), "density": 3.0},
}


def build_sim_model(name: str, gravity: str = "vertical", links: Sequence[float] | None = None,
                    density: float | None = None) -> RobotModel:
    """The named arm; ``links`` [m] and ``density`` [kg/m] override its rods (uniform rods)."""
    if name not in MODELS:
        raise ValueError(f"model {name!r}: known models are {list(MODELS)}")
    if gravity not in GRAVITY:
        raise ValueError(f"gravity {gravity!r}: allowed are {list(GRAVITY)}")
    d = _DEFAULTS[name]
    n = len(d["links"])
    if links is not None and len(links) != n:
        raise ValueError(f"model {name!r} has {n} links, got {len(links)} lengths {list(links)}")
    lengths = tuple(links) if links is not None else d["links"]
    if density is not None:
        return planar_chain(lengths, density=density, gravity=GRAVITY[gravity], name=name)
    if "masses" in d and links is None:
        return planar_chain(lengths, d["masses"], gravity=GRAVITY[gravity], name=name)
    return planar_chain(lengths, density=d.get("density", 1.0), gravity=GRAVITY[gravity], name=name)
