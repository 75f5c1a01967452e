"""One stereo frame's 3D result, as the per-frame core makes it.

The skeleton tracker (``core/skeleton/tracker.py``) returns it; the pipeline, the
triangulator node and the benchmarks read it.
"""

from dataclasses import dataclass, field

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints


@dataclass(frozen=True)
class ReconstructionResult:
    """The reconstruction of one stereo frame.

    Attributes:
        stamp_s: capture time, seconds.
        points_left: (16, 3) metres, left optical frame; NaN where LOST.
        points_world: (16, 3) metres, world frame (z up); NaN where LOST.
        states: (16,) uint8 ``TrackState``.
        reprojection_error_px: (16,) mean reprojection error of triangulated joints (NaN
            for joints not triangulated this frame).
        epipolar_residual_px: (16,) symmetric epipolar distance of the joint's pair (NaN
            when it was not seen in both views).
        hints_left, hints_right: where each joint is expected in each view's next image.
        initialised: whether labels exist (False until the first successful labelling).
        warnings: human-readable problems found in this frame (bad input, calibration or
            synchronisation trouble, failure to initialise).
    """

    stamp_s: float
    points_left: np.ndarray
    points_world: np.ndarray
    states: np.ndarray
    reprojection_error_px: np.ndarray
    epipolar_residual_px: np.ndarray
    hints_left: MarkerHints
    hints_right: MarkerHints
    initialised: bool
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @classmethod
    def lost(cls, stamp_s: float, warnings: tuple[str, ...] = ()) -> 'ReconstructionResult':
        """A frame with every joint LOST and no hints (nothing could be labelled)."""
        nan3 = np.full((NUM_JOINTS, 3), np.nan)
        nan = np.full(NUM_JOINTS, np.nan)
        return cls(stamp_s=stamp_s, points_left=nan3, points_world=nan3.copy(),
                   states=np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8),
                   reprojection_error_px=nan, epipolar_residual_px=nan.copy(),
                   hints_left=MarkerHints.none(), hints_right=MarkerHints.none(),
                   initialised=False, warnings=tuple(warnings))
