"""The trackers' hints for the next image: the model's projections, and label corrections.

Every joint the model can place gets a PREDICTED hint at its projection in the next frame
(the constant-velocity prediction of the fitted pose): a tracker that lost the marker searches
there. A TRACKED hint (a label) is sent only where the tracker's own labels disagree with the
model's assignment: the blob the model gave the joint (moved by the predicted image motion),
or, when the model rejected the blob the tracker follows, the joint's prediction, so the
tracker drops the wrong track. Where the two agree no label is sent and LK keeps tracking.
"""

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints


def view_hints(next_pixels: np.ndarray, fitted_pixels: np.ndarray, candidates: np.ndarray,
               assigned: np.ndarray, lk_joint: np.ndarray, lk_tracked: np.ndarray
               ) -> MarkerHints:
    """Hints for one view's tracker.

    Args:
        next_pixels: (16, 2) the joints' predicted raw pixels in the next image (NaN: none).
        fitted_pixels: (16, 2) the joints' fitted raw pixels in this image.
        candidates: (M, 2) this image's blobs, raw pixels.
        assigned: (16,) the candidate the model assigned each joint, -1 for none.
        lk_joint: (M,) the joint the tracker followed onto each candidate, -1 for none.
        lk_tracked: (16,) bool, joints the tracker reported TRACKED in this image.
    """
    positions = np.array(next_pixels, dtype=np.float64)
    states = np.where(np.all(np.isfinite(positions), axis=1), TrackState.PREDICTED,
                      TrackState.LOST).astype(np.uint8)
    for j in range(NUM_JOINTS):
        c = assigned[j]
        if c >= 0:
            if lk_joint[c] == j:
                continue              # the tracker already follows this blob as j
            motion = next_pixels[j] - fitted_pixels[j]
            if not np.all(np.isfinite(motion)):
                motion = np.zeros(2)
            positions[j] = candidates[c] + motion
            states[j] = TrackState.TRACKED
        elif lk_tracked[j] and np.all(np.isfinite(positions[j])):
            states[j] = TrackState.TRACKED   # drop the rejected track: re-find j here
    return MarkerHints(positions, states)
