"""One module per sensor. Each takes the true world state and the env's own
``np.random.Generator`` and returns numpy arrays (see :mod:`amber_env.measurements`)."""

from .camera import CameraSensor
from .odometry import OdometrySensor
from .schedule import Schedule
from .uwb import UWBSensor, uwb_pairs

__all__ = ["UWBSensor", "CameraSensor", "OdometrySensor", "uwb_pairs", "Schedule"]
