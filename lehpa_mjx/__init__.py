"""lehpa_mjx: deep-RL high-level control of a lower-limb exoskeleton in MuJoCo MJX."""

__version__ = "0.1.0"
