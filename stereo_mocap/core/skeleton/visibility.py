"""When each joint's marker was last seen, and the state that gives the joint.

TRACKED: a marker in both views, triangulated. PREDICTED: an estimate: a marker in one view
(the joint is placed on that view's ray, depth from the chain), or hidden in both views while
the body explains it (its capsules lie across both lines of sight, ``body.capsules``) for up
to ``predicted_timeout_s``. A joint unseen in both views that the body does not hide (the
model lost its marker) is LOST after ``unexplained_timeout_s``, by default at once: measured
on the CMU sessions such predictions were 9-25 cm off (mean) even in their first two frames,
so LOST is the honest state for them.

A PREDICTED joint is also LOST while the frame fixes it worse than ``max_sigma_m``
(``uncertainty``: the fit's standard deviation of its position). A joint seen in one view
whose depth the chain does not fix (a knee and an ankle both in one view swing about the hip
in depth) was 40-180 mm off on the CMU sessions; one whose neighbours are triangulated, or one
hidden for a frame with its limb held, is fixed to a few centimetres and kept. (With a camera
silent the tracker passes zero deviations: then every joint rests on one view and stays
PREDICTED.)
"""

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.states import TrackState


class JointVisibility:
    """Per joint and view, when its marker was last assigned; per frame, what hides it.

    Args:
        predicted_timeout_s: a joint the body hides in both views is LOST after this long.
        unexplained_timeout_s: one unseen in both views that the body does not hide, after
            this long (0: at once).
        max_sigma_m: a joint not TRACKED whose position's standard deviation exceeds this is
            LOST, metres.
    """

    def __init__(self, predicted_timeout_s: float, unexplained_timeout_s: float,
                 max_sigma_m: float):
        self._timeouts = (predicted_timeout_s, unexplained_timeout_s)
        self._max_sigma_m = max_sigma_m
        self.reset()

    def reset(self) -> None:
        """Forget every sighting."""
        self.last_seen = np.full((2, NUM_JOINTS), -np.inf)     # per view, stamp, seconds
        self._last_any = np.full(NUM_JOINTS, -np.inf)          # in either view
        self._last_fitted = -np.inf
        self._behind_body = np.zeros(NUM_JOINTS, dtype=bool)   # in both views, this frame

    def start_frame(self) -> None:
        """Begin a tracked frame: the body hides every joint until a view says otherwise."""
        self._behind_body = np.ones(NUM_JOINTS, dtype=bool)

    def hidden_in_view(self, view: int, behind: np.ndarray) -> np.ndarray:
        """Record which joints the body hides in ``view``; returns those it keeps from blobs.

        Predicted occlusion only keeps a joint that is already unseen in this view from
        taking a blob: one seen in the last fitted frame is not dropped on a prediction.

        Args:
            view: 0 left, 1 right.
            behind: (16,) bool, joints whose line of sight the body's capsules cross.
        """
        self._behind_body &= behind
        return behind & (self.last_seen[view] < self._last_fitted)

    def states(self, stamp_s: float, seen: np.ndarray, segment_measured: np.ndarray,
               sigma_m: np.ndarray) -> np.ndarray:
        """Record this frame's sightings and return the joints' states.

        Args:
            stamp_s: the frame's stamp, seconds.
            seen: (2, 16) bool, joints with a marker assigned in each view.
            segment_measured: (16,) bool, joints whose segment the person model has
                measured (one never measured sits at the prior's length: no estimate).
            sigma_m: (16,) each joint's position standard deviation after the fit, metres
                (``uncertainty.joint_sigmas_m``).

        Returns:
            (16,) uint8 ``TrackState``.
        """
        self.last_seen[seen] = stamp_s
        self._last_fitted = stamp_s
        any_view = np.any(seen, axis=0)
        self._last_any[any_view] = stamp_s
        predicted_timeout, unexplained_timeout = self._timeouts
        timeout = np.where(self._behind_body, predicted_timeout, unexplained_timeout)
        states = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        states[any_view | (stamp_s - self._last_any <= timeout)] = TrackState.PREDICTED
        states[~segment_measured | ~(sigma_m <= self._max_sigma_m)] = TrackState.LOST
        states[np.all(seen, axis=0)] = TrackState.TRACKED
        return states
