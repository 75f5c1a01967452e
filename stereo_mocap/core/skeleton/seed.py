"""A second start for the fit: the limbs posed on the joints triangulated this frame.

A limb swinging towards or away from the cameras moves its markers mostly in depth, where the
forward and the backward swing look alike in each image and the fit from the prediction may
settle on the mirror one; the triangulated points tell them apart. Root and chest stay
predicted; the limbs' angles come from the joint-angle solver on the triangulated joints (the
predicted angles held where a limb has none).
"""

import numpy as np

from stereo_mocap.core.body.joint_angles import DOF_NAMES, JointAngleSolver
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.skeleton.fit import BodyPose
from stereo_mocap.core.states import TrackState

# The limbs' joints and angles (shoulders, elbows, hips, knees, and what they move).
_LIMB_JOINTS = np.array([JOINT_INDEX[f'{side}_{name}'] for side in 'rl'
                         for name in ('elbow', 'wrist', 'knee', 'ankle')])
_LIMB_DOFS = np.array([i for i, name in enumerate(DOF_NAMES)
                       if name.split('_')[1] in ('shoulder', 'elbow', 'hip', 'knee')])
# A seed closer than this to the prediction (every angle) is not worth a fit, radians.
_MIN_CHANGE_RAD = 0.05


class TriangulatedSeed:
    """Seeds for the fit, with a joint-angle solver kept for the person's skeleton.

    The solver is built when first needed (it costs about 1 ms) and again when the
    skeleton changes.
    """

    def __init__(self):
        self._solver: JointAngleSolver | None = None
        self._skeleton: Skeleton | None = None

    def __call__(self, skeleton: Skeleton, both: np.ndarray, markers: np.ndarray,
                 predicted: BodyPose, predicted_positions: np.ndarray,
                 limits: np.ndarray) -> BodyPose | None:
        """The predicted pose with its limbs' angles solved on the triangulated joints.

        Args:
            skeleton: the person's skeleton.
            both: (K,) joints with a marker in both views.
            markers: (K, 3) their triangulated markers, metres, world frame.
            predicted: the motion model's prediction.
            predicted_positions: (16, 3) its joints, metres, world frame.
            limits: (21, 2) joint-angle limits, radians.

        Returns:
            The seed, or None when no limb joint is triangulated or the seed is the
            prediction within ``_MIN_CHANGE_RAD``.
        """
        if not np.any(np.isin(both, _LIMB_JOINTS)):
            return None
        points = predicted_positions.copy()
        states = np.full(NUM_JOINTS, TrackState.PREDICTED, dtype=np.uint8)
        points[both] = markers
        states[both] = TrackState.TRACKED
        if self._skeleton is not skeleton:
            self._solver, self._skeleton = JointAngleSolver(skeleton), skeleton
        self._solver.hold(predicted.dofs)
        pose = self._solver.solve(points, states)
        dofs = predicted.dofs.copy()
        dofs[_LIMB_DOFS] = np.asarray(pose.dof_positions)[_LIMB_DOFS]
        dofs = np.clip(dofs, limits[:, 0], limits[:, 1])
        if np.max(np.abs(dofs - predicted.dofs)) < _MIN_CHANGE_RAD:
            return None
        return BodyPose(predicted.root_position, predicted.root_rotation, dofs)
