"""lehpa_mjx: deep-RL high-level control of a lower-limb exoskeleton in MuJoCo MJX.

Importing the package, or any of its modules, sets nothing up: the commands do
(lehpa_mjx.infra.runtime). lehpa_mjx.policy_numpy, the exports' reader, needs numpy alone.
"""

__version__ = "0.1.0"
