"""Person-specific bone lengths, measured from the first tracked frames and then frozen.

The method's bone-length constraint (method.md, "where we go beyond"): each segment of the
skeleton is rigid, so once a person's segment lengths are known they can complete a joint seen
in one view only (ray-sphere intersection) and reject left/right swaps. ``BoneLengthEstimator``
measures them: for each segment in ``SEGMENTS``, the median of its length over the first
``num_frames`` frames in which both of its ends are TRACKED (measured, not predicted), then
held fixed. The median ignores a few outlier frames (a swapped or mis-triangulated marker).

Rows follow ``JOINT_NAMES``: entry j is the segment ending at joint j (its parent to j), as in
``Skeleton.bone_lengths``; entry 0 (the root) is always 0. Metres.
"""

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, SEGMENTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState

J = JOINT_INDEX
_PARENT = np.array([parent for parent, _ in SEGMENTS])
_CHILD = np.array([child for _, child in SEGMENTS])


class BoneLengthEstimator:
    """Median segment lengths over the first frames where both ends are tracked, then frozen.

    Example:
        >>> estimator = BoneLengthEstimator(num_frames=30)
        >>> for points, states in frames:          # doctest: +SKIP
        ...     estimator.update(points, states)
        >>> person = estimator.skeleton(Skeleton.from_height(1.75))   # doctest: +SKIP
    """

    def __init__(self, num_frames: int = 30):
        """Create the estimator.

        Args:
            num_frames: measurements per segment before its length is frozen (>= 1).
        """
        if int(num_frames) != num_frames or num_frames < 1:
            raise StereoMocapError(f'num_frames must be a positive integer, got {num_frames!r}')
        self.num_frames = int(num_frames)
        self.reset()

    def reset(self) -> None:
        """Forget every measurement and frozen length."""
        # One row of samples per segment child joint; NaN where not yet measured.
        self._samples = np.full((NUM_JOINTS, self.num_frames), np.nan)
        self._counts = np.zeros(NUM_JOINTS, dtype=int)
        self._frozen = np.full(NUM_JOINTS, np.nan)
        self._frozen[0] = 0.0

    def update(self, points: np.ndarray, tracked: np.ndarray) -> np.ndarray:
        """Add one frame.

        Args:
            points: (16, 3) joint positions, metres, any fixed frame.
            tracked: (16,) bool (True = measured in this frame), or (16,) ``TrackState``
                values (only TRACKED counts: a predicted position says nothing about the
                person's bones).

        Returns:
            (16,) bool, the segments (by child joint) that received a sample this frame.

        Raises:
            StereoMocapError: bad shapes.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (NUM_JOINTS, 3):
            raise StereoMocapError(f'points must be ({NUM_JOINTS}, 3) metres, got {points.shape}')
        tracked = np.asarray(tracked)
        if tracked.shape != (NUM_JOINTS,):
            raise StereoMocapError(f'tracked must have shape ({NUM_JOINTS},), got {tracked.shape}')
        if tracked.dtype != bool:
            # State values: PREDICTED (2) would be truthy, so compare, never cast.
            tracked = tracked == TrackState.TRACKED
        # A non-finite point marked as tracked is not a measurement.
        measured = tracked & np.all(np.isfinite(points), axis=1)
        lengths = np.linalg.norm(points[_CHILD] - points[_PARENT], axis=1)
        sampled = np.zeros(NUM_JOINTS, dtype=bool)
        take = (measured[_CHILD] & measured[_PARENT] & (lengths > 0.0)
                & (self._counts[_CHILD] < self.num_frames))
        for child, length in zip(_CHILD[take], lengths[take], strict=True):
            self._samples[child, self._counts[child]] = length
            self._counts[child] += 1
            sampled[child] = True
            if self._counts[child] == self.num_frames:
                self._frozen[child] = float(np.median(self._samples[child]))
        return sampled

    @property
    def lengths(self) -> np.ndarray:
        """(16,) frozen segment lengths, metres (NaN until a segment has ``num_frames``)."""
        return self._frozen.copy()

    @property
    def provisional_lengths(self) -> np.ndarray:
        """(16,) metres: frozen lengths, else the median of the samples so far, else NaN."""
        out = self._frozen.copy()
        for child in _CHILD:
            if np.isnan(out[child]) and self._counts[child]:
                out[child] = float(np.median(self._samples[child, :self._counts[child]]))
        return out

    @property
    def sample_counts(self) -> np.ndarray:
        """(16,) int, samples collected per segment (0 for the root)."""
        return self._counts.copy()

    @property
    def is_ready(self) -> bool:
        """True once every one of the 15 segments is frozen."""
        return bool(np.all(np.isfinite(self._frozen)))

    def skeleton(self, default: Skeleton | None = None) -> Skeleton:
        """A person-specific skeleton: the measured lengths along the default rest directions.

        Each segment uses its frozen length, else the median of its samples so far, else (never
        measured) the default's length. The pelvis height is set so the lower ankle stays as
        high above the floor as in the default's rest pose.

        Args:
            default: the skeleton whose rest directions and fallback lengths are used
                (``Skeleton.from_height()`` when None).

        Returns:
            The person's skeleton.
        """
        default = Skeleton.from_height() if default is None else default
        lengths = self.provisional_lengths
        unknown = np.isnan(lengths)
        lengths[unknown] = default.bone_lengths[unknown]
        directions = default.offsets / np.maximum(default.bone_lengths, 1e-12)[:, None]
        offsets = directions * lengths[:, None]
        offsets[0] = 0.0
        # No marker shows how high the ankle is above the floor: scale the default's gap by
        # the leg length, then put the pelvis that far above the lower ankle.
        legs = np.array([[J['l_knee'], J['l_ankle']], [J['r_knee'], J['r_ankle']]])
        default_rest = default.rest_positions()
        floor_gap = default_rest[legs[:, 1], 2].min() * (
            lengths[legs].sum() / default.bone_lengths[legs].sum())
        person = Skeleton(offsets=offsets, pelvis_height=default.pelvis_height)
        drop = person.pelvis_height - person.rest_positions()[legs[:, 1], 2].min()
        return Skeleton(offsets=offsets, pelvis_height=float(drop + floor_gap))
