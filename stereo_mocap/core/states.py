"""Per-joint tracking state, shared by the trackers, the reconstruction and the solver."""

from enum import IntEnum


class TrackState(IntEnum):
    """What we know about a joint in one frame (the value is what goes on the wire).

    LOST: no position (NaN), or a held last value flagged as stale.
    TRACKED: measured in this frame.
    PREDICTED: not measured in this frame; the position is a prediction.
    """

    LOST = 0
    TRACKED = 1
    PREDICTED = 2
