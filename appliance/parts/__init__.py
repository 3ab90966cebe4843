"""The daemon's parts, each owning one job of the box and its faults (see docs/design.md).

=============  ==========================  =====================================================
part           config sections             owns
=============  ==========================  =====================================================
Playlist       song, audio, engine         song session (database, engine, player), playlist,
                                           the halt and its retry, engine faults
SensorHub      sensor                      reader threads, song-time anchoring, presence,
                                           dropped samples, unusable URLs retried
Screen         display                     display backend and its fallback, snapshots
Outputs        outputs                     BVH recorder, OSC sender
ControlPort    control                     the control socket server, requests checked
                                           against what a remote may name
=============  ==========================  =====================================================
"""

from .base import Part, describe
from .control_port import ControlPort
from .outputs import Outputs
from .playlist import Playlist, Session, open_session
from .screen import Screen
from .sensor_hub import SensorHub, SensorLink

__all__ = ["ControlPort", "Outputs", "Part", "Playlist", "Screen", "SensorHub", "SensorLink", "Session",
           "describe", "open_session"]
