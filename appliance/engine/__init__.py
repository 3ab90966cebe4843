"""The real-time dance engine (METHOD.md steps 6-9), pure numpy.

``DanceEngine(db, settings=EngineSettings(), seed=0)`` turns a song database and a stream of
accelerometer samples into one :class:`PoseFrame` per displayed frame; the daemon runs it on the
audio clock, ``dancebox render`` on a virtual one.
"""

from .engine import DECISION_LOG_LENGTH, DanceEngine, ForwardKinematics, PoseFrame
from .settings import GRAVITY_MODES, SWITCH_POINTS, EngineSettings
from .user_intensity import UserIntensity

__all__ = [
    "DECISION_LOG_LENGTH", "DanceEngine", "EngineSettings", "ForwardKinematics", "GRAVITY_MODES",
    "PoseFrame", "SWITCH_POINTS", "UserIntensity",
]
