"""Where each marker sits relative to the fitted body, remembered for when it is not measured.

The body model is a chain of rigid segments; a real person is not. On the CMU sessions the
spine bends where the model has two rigid bodies and the model's shoulders and neck settle
5-15 cm from the person's markers, mostly in depth (at 5 m on a 0.3 m baseline the image
barely tells). A joint triangulated from both views is published as its marker, so this does
not show while it is seen; but a joint seen in one view only, or hidden, is placed from the
model, and took the model's error with it: 10-15 cm on 02_01 and 131_01.

That error is mostly a property of the person, not of the frame: it holds while the joint is
unseen. So every frame the offset of each two-view marker from its fitted joint is kept, in
the frame of the joint's parent segment (it turns with the body; a world-frame offset held
through a turn would point the wrong way), smoothed over frames (a single frame's offset
carries the centroid bias of a marker going out of sight). A joint without a measurement
uses its own last offset, or, if it was never measured, its parent's offset this frame (the
subtree shifted as a whole with the nearest measured ancestor).
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS, PARENTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tunables import tunable

# Each joint's offset is kept in this joint's frame: the parent's (the root's own).
_FRAME_OF = np.maximum(np.asarray(PARENTS), 0)


@dataclass(frozen=True)
class OffsetConfig:
    """Tunables of the marker offsets.

    Attributes:
        smoothing: weight of a new measurement in the running offset (0-1; 1 keeps the
            last frame's offset alone).
    """

    smoothing: float = tunable(
        0.3, "weight of a new measurement in the running offset (0-1; 1 keeps the last frame's "
        'offset alone)')

    def __post_init__(self):
        if not 0.0 < self.smoothing <= 1.0:
            raise StereoMocapError('skeleton.offsets.smoothing must be in (0, 1]')


class MarkerOffsets:
    """Running offsets of the markers from the fitted joints, in the parents' frames.

    Args:
        config: tunables.
    """

    def __init__(self, config: OffsetConfig | None = None):
        self.config = config or OffsetConfig()
        self.reset()

    def reset(self) -> None:
        """Forget every offset (a new person, or the tracker restarted)."""
        self.local = np.zeros((NUM_JOINTS, 3))    # (16, 3) metres, in each joint's frame
        self.known = np.zeros(NUM_JOINTS, dtype=bool)

    def place(self, model: np.ndarray, frames: np.ndarray, measured: np.ndarray,
              is_measured: np.ndarray) -> np.ndarray:
        """Learn this frame's offsets and place every joint.

        Args:
            model: (16, 3) the fitted joints, metres, world frame.
            frames: (16, 3, 3) the fitted joints' frames in the world.
            measured: (16, 3) the joints triangulated from both views (rows where
                ``is_measured``), metres, world frame.
            is_measured: (16,) bool.

        Returns:
            (16, 3) the measured joints where measured, elsewhere the model's joint moved by
            its offset (its own, or the nearest measured ancestor's), metres, world frame.
        """
        segment = frames[_FRAME_OF]                           # (16, 3, 3)
        offset = np.where(is_measured[:, None], measured - model, 0.0)
        local = np.einsum('jba,jb->ja', segment, offset)      # R^T offset, per joint
        fresh = is_measured & ~self.known
        seen = is_measured & self.known
        self.local[fresh] = local[fresh]
        self.local[seen] += self.config.smoothing * (local[seen] - self.local[seen])
        self.known |= is_measured
        held = np.einsum('jab,jb->ja', segment, self.local)   # back to the world
        for j in range(NUM_JOINTS):              # parents come before their children
            if not is_measured[j]:
                if self.known[j]:
                    offset[j] = held[j]
                elif PARENTS[j] >= 0:
                    offset[j] = offset[PARENTS[j]]
                elif np.any(is_measured):
                    offset[j] = np.mean(offset[is_measured], axis=0)
        return np.where(is_measured[:, None], measured, model + offset)
