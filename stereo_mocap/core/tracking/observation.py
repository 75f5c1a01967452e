"""What a per-camera tracker reports, and the hints the reconstruction sends back to it.

Both carry one row per joint in ``JOINT_NAMES`` order (16 rows), pixels in the camera's
distorted image (as the tracker sees it), NaN where there is no position.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState


def _checked(name: str, array, shape: tuple, dtype) -> np.ndarray:
    out = np.asarray(array, dtype=dtype)
    if out.shape != shape:
        raise StereoMocapError(f'{name} must have shape {shape}, got {out.shape}')
    out = out.copy()
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class ViewObservation:
    """One camera's markers in one frame.

    Attributes:
        positions: (16, 2) float64 pixels; NaN where the joint is LOST.
        states: (16,) uint8 ``TrackState`` values.
        errors: (16,) float64 pixels: how far the tracked position moved when snapped to its
            blob, or the forward-backward LK error (NaN when not measured).
        blobs: (M, 2) float64 pixels: detected marker blobs that no joint claimed (candidates
            for labelling and for re-acquisition along an epipolar line).
    """

    positions: np.ndarray
    states: np.ndarray
    errors: np.ndarray
    blobs: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, 'positions',
                           _checked('positions', self.positions, (NUM_JOINTS, 2), np.float64))
        object.__setattr__(self, 'states',
                           _checked('states', self.states, (NUM_JOINTS,), np.uint8))
        object.__setattr__(self, 'errors',
                           _checked('errors', self.errors, (NUM_JOINTS,), np.float64))
        blobs = np.asarray(self.blobs, dtype=np.float64).reshape(-1, 2)
        object.__setattr__(self, 'blobs', _checked('blobs', blobs, blobs.shape, np.float64))

    @classmethod
    def empty(cls, blobs: np.ndarray | None = None) -> 'ViewObservation':
        """All joints LOST (before labelling), with optional unclaimed blobs."""
        return cls(np.full((NUM_JOINTS, 2), np.nan),
                   np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8),
                   np.full(NUM_JOINTS, np.nan),
                   np.zeros((0, 2)) if blobs is None else blobs)

    @property
    def tracked(self) -> np.ndarray:
        """(16,) bool: joints measured in this frame."""
        return self.states == TrackState.TRACKED


@dataclass(frozen=True)
class MarkerHints:
    """Where the reconstruction expects each joint in the tracker's next image.

    Attributes:
        positions: (16, 2) float64 pixels, NaN for no hint.
        states: (16,) uint8 ``TrackState``: TRACKED means a label (adopt the blob nearest
            this position, replacing the tracker's own track: initial labels and swap
            corrections); PREDICTED means a prediction (search its neighbourhood if the
            joint is not being tracked); LOST means no hint.
    """

    positions: np.ndarray
    states: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, 'positions',
                           _checked('positions', self.positions, (NUM_JOINTS, 2), np.float64))
        object.__setattr__(self, 'states',
                           _checked('states', self.states, (NUM_JOINTS,), np.uint8))

    @classmethod
    def none(cls) -> 'MarkerHints':
        """No hints at all."""
        return cls(np.full((NUM_JOINTS, 2), np.nan),
                   np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8))
