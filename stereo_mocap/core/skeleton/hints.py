"""The trackers' hints for the next image: the model's projections, and label corrections.

Every joint the model can place gets a PREDICTED hint at its projection, with the image
velocity of the constant-velocity prediction of the fitted pose: a tracker that lost the
marker searches where that puts it in its image. A TRACKED hint (a label) is sent only where
the tracker's own labels disagree with the model's assignment: the blob the model gave the
joint (carried by the same velocity), or, when the model rejected the blob the tracker
follows, the joint's prediction, so the tracker drops the wrong track. Where the two agree
no label is sent and LK keeps tracking.
"""

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import BodyPose
from stereo_mocap.core.skeleton.kinematics import BodyKinematics
from stereo_mocap.core.skeleton.labels import ViewCandidates
from stereo_mocap.core.skeleton.motion import MotionModel
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints


def view_hints(stamp_s: float, dt_s: float, next_pixels: np.ndarray,
               fitted_pixels: np.ndarray, candidates: np.ndarray, assigned: np.ndarray,
               lk_joint: np.ndarray, lk_tracked: np.ndarray) -> MarkerHints:
    """Hints for one view's tracker, stamped with this pair and carrying image velocities.

    A hint's position is where the joint is at ``stamp_s`` (the fitted joint, or the blob
    the model gave it) and its velocity the model's image motion to the next frame, so the
    tracker carries it to its own image's stamp: the next frame's prediction when it comes
    on time, further along when the hint is late.

    Args:
        stamp_s: the pair's capture stamp, seconds.
        dt_s: the frame interval the prediction spans, seconds (> 0).
        next_pixels: (16, 2) the joints' predicted raw pixels ``dt_s`` later (NaN: none).
        fitted_pixels: (16, 2) the joints' fitted raw pixels in this image.
        candidates: (M, 2) this image's blobs, raw pixels.
        assigned: (16,) the candidate the model assigned each joint, -1 for none.
        lk_joint: (M,) the joint the tracker followed onto each candidate, -1 for none.
        lk_tracked: (16,) bool, joints the tracker reported TRACKED in this image.
    """
    velocities = np.nan_to_num((next_pixels - fitted_pixels) / dt_s)
    positions = np.array(fitted_pixels, dtype=np.float64)
    states = np.where(np.all(np.isfinite(positions), axis=1), TrackState.PREDICTED,
                      TrackState.LOST).astype(np.uint8)
    for j in range(NUM_JOINTS):
        c = assigned[j]
        if c >= 0:
            if lk_joint[c] == j:
                continue              # the tracker already follows this blob as j
            positions[j] = candidates[c]
            states[j] = TrackState.TRACKED
        elif lk_tracked[j] and np.all(np.isfinite(positions[j])):
            states[j] = TrackState.TRACKED   # drop the rejected track: re-find j here
    return MarkerHints(positions, states, stamp_s, velocities)


def frame_hints(kinematics: BodyKinematics, views: CameraViews, motion: MotionModel,
                pose: BodyPose, stamp_s: float, dt_s: float, data: list[ViewCandidates],
                assigned: np.ndarray, fitted_pixels: np.ndarray
                ) -> tuple[MarkerHints, MarkerHints]:
    """Both trackers' hints after a frame's fit (``view_hints`` for each view).

    Args:
        kinematics: the person's body.
        views: the cameras.
        motion: the motion model; its prediction of ``pose`` ``dt_s`` on gives the hints'
            velocities.
        pose: the frame's fitted pose.
        stamp_s: the pair's stamp, seconds.
        dt_s: the frame interval, seconds.
        data: each view's candidates.
        assigned: (2, 16) the candidate assigned each joint per view, -1 for none.
        fitted_pixels: (2, 16, 2) the fitted joints' ideal pixels.
    """
    upcoming = motion.predict(pose, dt_s)
    positions, _ = kinematics.forward(upcoming.root_position, upcoming.root_rotation,
                                      upcoming.dofs)
    next_pixels, _ = views.project(positions)
    left, right = (view_hints(stamp_s, dt_s, views.raw_pixels(v, next_pixels[v]),
                              views.raw_pixels(v, fitted_pixels[v]), data[v].raw,
                              assigned[v], data[v].lk_joint, data[v].lk_tracked)
                   for v in range(2))
    return left, right
