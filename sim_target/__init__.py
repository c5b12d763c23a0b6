"""The simulated motor drives and F/T sensor: the hardware stand-in, speaking the DBC protocol."""
from sim_target.faults import FaultSpec, load_faults
from sim_target.plant import ForcePulse, FrictionSpec, Plant, WallSpec
from sim_target.sensors import SensorSpec
from sim_target.sim_spec import SimSpec, WireSpec
from sim_target.target import SimTarget

__all__ = ["FaultSpec", "ForcePulse", "FrictionSpec", "Plant", "SensorSpec", "SimSpec", "SimTarget",
           "WallSpec", "WireSpec", "load_faults"]
