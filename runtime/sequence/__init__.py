"""Time and rigs: frame sequences, the motion model over database charts, camera rigs, the stream."""

from .fallback import Decider, decide
from .graph import OrderChart, PoseChart
from .hmm import Observation, SequenceFilter, Step
from .pace import Fall
from .params import MODES, SequenceParams
from .rig import Rig
from .runner import SequenceOptions, SequenceRunner, StreamLocalizer

__all__ = [
    "MODES",
    "Decider",
    "Fall",
    "Observation",
    "OrderChart",
    "PoseChart",
    "Rig",
    "SequenceFilter",
    "SequenceOptions",
    "SequenceParams",
    "SequenceRunner",
    "Step",
    "StreamLocalizer",
    "decide",
]
