"""The HIL impedance-control service: config, loop, safety, Zenoh setpoints, CLI."""
__version__ = "0.1.0"
