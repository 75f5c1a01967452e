"""What the tracker publishes for a frame: its joints and the frame's result.

A joint with a marker in both views is published as its triangulated marker: two views fix
its depth to a few millimetres, while the body fit's depth is only as good as the model
matches this person (a spine that bends where the model has two rigid bodies shifts the fit
in depth at little pixel cost). Any other joint is the model's, moved by the offset its
marker had from the model when last measured (``offsets``); one seen in one view is then
moved onto that view's ray (exact in the image, depth from the chain).
"""

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.assignment import symmetric_epipolar_distance
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import FitResult
from stereo_mocap.core.skeleton.labels import ViewCandidates
from stereo_mocap.core.skeleton.offsets import MarkerOffsets
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints


def published_positions(offsets: MarkerOffsets, views: CameraViews, fit: FitResult,
                        markers: np.ndarray, data: list[ViewCandidates],
                        assigned: np.ndarray) -> np.ndarray:
    """(16, 3) the published joints, world frame, metres: markers where measured, else the model.

    Args:
        offsets: the markers' last offsets from the model (updated where measured).
        views: the cameras.
        fit: the frame's fit.
        markers: (16, 3) joints triangulated from both views, NaN where not.
        data: each view's candidates.
        assigned: (2, 16) the candidate assigned each joint per view, -1 for none.
    """
    measured = np.all(np.isfinite(markers), axis=1)
    out = offsets.place(np.asarray(fit.positions), fit.frames, markers, measured)
    for v in range(2):
        one = np.flatnonzero((assigned[v] >= 0) & (assigned[1 - v] < 0))
        if one.size:
            out[one] = views.onto_rays(v, data[v].ideal[assigned[v, one]], out[one])
    return out


def frame_result(stamp_s: float, to_left, fundamental: np.ndarray, positions: np.ndarray,
                 states: np.ndarray, residuals_px: np.ndarray, data: list[ViewCandidates],
                 assigned: np.ndarray, both: np.ndarray, hints: tuple[MarkerHints, MarkerHints],
                 warnings: list[str]) -> ReconstructionResult:
    """A fitted frame's result: LOST joints blanked, reprojection and epipolar residuals.

    The frame has labels (``initialised``), even when it loses the tracking.

    Args:
        stamp_s: the pair's stamp, seconds.
        to_left: maps (N, 3) world points to the left optical frame.
        fundamental: (3, 3) F between both views' ideal pixels.
        positions: (16, 3) ``published_positions``.
        states: (16,) ``TrackState``.
        residuals_px: (2, 16) the fit's marker residuals per view, NaN where none.
        data: each view's candidates.
        assigned: (2, 16) the candidate assigned each joint per view, -1 for none.
        both: indices of the joints with a marker in both views.
        hints: the trackers' hints for the next images.
        warnings: the frame's warnings.
    """
    points_world = np.where((states == TrackState.LOST)[:, None], np.nan, positions)
    used = np.isfinite(residuals_px)
    with np.errstate(invalid='ignore'):
        reprojection = (np.where(used, residuals_px, 0.0).sum(axis=0)
                        / np.where(used.any(axis=0), used.sum(axis=0), np.nan))
    epipolar = np.full(NUM_JOINTS, np.nan)
    if both.size:
        epipolar[both] = symmetric_epipolar_distance(
            fundamental, data[0].ideal[assigned[0, both]], data[1].ideal[assigned[1, both]])
    return ReconstructionResult(
        stamp_s=stamp_s, points_left=to_left(points_world), points_world=points_world,
        states=states, reprojection_error_px=reprojection, epipolar_residual_px=epipolar,
        hints_left=hints[0], hints_right=hints[1], initialised=True,
        warnings=tuple(warnings))
