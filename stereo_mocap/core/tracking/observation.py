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

    A hint is a position with an image velocity and a stamp: a tracker whose image was taken
    at ``t`` uses ``positions + velocities * (t - stamp_s)`` (``MarkerTracker.update``), so a
    hint that arrives a frame or two late is carried to the image it is used for instead of
    being dropped.

    Attributes:
        positions: (16, 2) float64 pixels, NaN for no hint.
        states: (16,) uint8 ``TrackState``: TRACKED means a label (adopt the blob nearest
            this position, replacing the tracker's own track: initial labels and swap
            corrections); PREDICTED means a prediction (search its neighbourhood if the
            joint is not being tracked); LOST means no hint.
        stamp_s: the time ``positions`` refer to, seconds: the capture stamp of the stereo
            pair the hints were computed from (the header stamp of a joints_2d_hint cloud).
            NaN: no stamp, the positions are used as they are.
        velocities: (16, 2) float64 image velocity of each hint, pixels per second (0 where
            unknown; NaN is read as 0).
    """

    positions: np.ndarray
    states: np.ndarray
    stamp_s: float = float('nan')
    velocities: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, 'positions',
                           _checked('positions', self.positions, (NUM_JOINTS, 2), np.float64))
        object.__setattr__(self, 'states',
                           _checked('states', self.states, (NUM_JOINTS,), np.uint8))
        try:
            stamp = float(self.stamp_s)
        except (TypeError, ValueError):
            raise StereoMocapError(f'stamp_s must be a number of seconds (NaN for none), '
                                   f'got {self.stamp_s!r}') from None
        object.__setattr__(self, 'stamp_s', stamp)
        velocities = (np.zeros((NUM_JOINTS, 2)) if self.velocities is None
                      else np.nan_to_num(np.asarray(self.velocities, dtype=np.float64),
                                         nan=0.0, posinf=0.0, neginf=0.0))
        object.__setattr__(self, 'velocities',
                           _checked('velocities', velocities, (NUM_JOINTS, 2), np.float64))

    @classmethod
    def none(cls) -> 'MarkerHints':
        """No hints at all."""
        return cls(np.full((NUM_JOINTS, 2), np.nan),
                   np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8))

    def at(self, stamp_s: float) -> 'MarkerHints':
        """These hints carried to ``stamp_s`` (seconds) with their velocities.

        Hints without a stamp (NaN) come back unchanged. The result carries ``stamp_s``.
        """
        if not np.isfinite(self.stamp_s) or stamp_s == self.stamp_s:
            return self
        moved = self.positions + self.velocities * (float(stamp_s) - self.stamp_s)
        return MarkerHints(moved, self.states, stamp_s, self.velocities)

    def stamped(self, stamp_s: float) -> 'MarkerHints':
        """These hints with ``stamp_s`` as their stamp if they have none (else unchanged)."""
        if np.isfinite(self.stamp_s):
            return self
        return MarkerHints(self.positions, self.states, stamp_s, self.velocities)
