"""The simulated motor drives and F/T sensor: the hardware stand-in, speaking the DBC protocol."""
from sim_target.plant import Plant, WallSpec
from sim_target.target import SimSpec, SimTarget

__all__ = ["Plant", "SimSpec", "SimTarget", "WallSpec"]
