"""AnyAmber Gym's world: a PettingZoo swarm environment with realistic robot sensing.

Nothing here imports the tracker or RL code (``amber_loc``, ``agents``).
"""

from . import swarm_v0
from .belief import Belief
from .config import EnvConfig, load_config
from .measurements import GroundTruth, MeasurementFrame, SensorLayout

__all__ = ["swarm_v0", "Belief", "EnvConfig", "load_config", "GroundTruth", "MeasurementFrame",
           "SensorLayout"]
__version__ = "0.1.0"
