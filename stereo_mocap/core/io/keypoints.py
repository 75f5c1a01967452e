"""Which named keypoint of another tool marks which of our 16 joints (``JOINT_NAMES``).

OpenPose BODY_25B keypoints and Pose2Sim's TRC markers share names (Pose2Sim names its
markers after its BODY_25B skeleton): ``RHip``, ``Neck``, ``Head``, ... One table serves both.

What the keypoints are, against our markers (``core/body/skeleton.py``):

* shoulders, elbows, wrists, hips, knees, ankles: the detector's joint of the same name.
  OpenPose's hips are the visible hip points, close to but not the hip joint centres.
* ``neck`` = ``Neck``: OpenPose calls keypoint 17 ``UpperNeck`` (from MPII); Pose2Sim's TRC
  puts it 6 cm from the shoulder midpoint (median, 2.4 cm above it). Our neck marker sits
  at the shoulder midpoint.
* ``head`` = ``Head``: OpenPose's keypoint 18 is ``HeadTop`` (the vertex). Our head marker
  is midway between chin and vertex, about 0.065 H (11 cm for H = 1.75 m) lower: a fit to
  our skeleton must allow for that offset; a triangulation comparison is unaffected.
* ``pelvis`` and ``chest``: no keypoint; they stay UNOBSERVED. The hip midpoint is not our
  pelvis: our pelvis marker sits 0.05 H (9 cm) above the hip joint centres, so using the
  midpoint would bias the root by that much. The chest (0.72 H on the spine) has no
  counterpart either.
"""

from collections.abc import Sequence

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_NAMES, NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError

# Our joint -> the Pose2Sim/OpenPose keypoint name that marks it.
KEYPOINT_OF_JOINT: dict[str, str] = {
    'neck': 'Neck', 'head': 'Head',
    'r_shoulder': 'RShoulder', 'r_elbow': 'RElbow', 'r_wrist': 'RWrist',
    'l_shoulder': 'LShoulder', 'l_elbow': 'LElbow', 'l_wrist': 'LWrist',
    'r_hip': 'RHip', 'r_knee': 'RKnee', 'r_ankle': 'RAnkle',
    'l_hip': 'LHip', 'l_knee': 'LKnee', 'l_ankle': 'LAnkle',
}
# Joints no keypoint marks (see the module docstring for why the hip midpoint is not used).
UNOBSERVED_JOINTS: tuple[str, ...] = tuple(j for j in JOINT_NAMES if j not in KEYPOINT_OF_JOINT)


def joint_columns(keypoint_names: Sequence[str]) -> np.ndarray:
    """(16,) int: for each of our joints, its column among ``keypoint_names``, or -1 if none.

    Args:
        keypoint_names: the other tool's keypoint names, in its column order.

    Raises:
        StereoMocapError: a keypoint our table needs appears twice (ambiguous).
    """
    names = list(keypoint_names)
    columns = np.full(NUM_JOINTS, -1, dtype=np.int64)
    for j, joint in enumerate(JOINT_NAMES):
        keypoint = KEYPOINT_OF_JOINT.get(joint)
        if keypoint is None or keypoint not in names:
            continue
        if names.count(keypoint) > 1:
            raise StereoMocapError(f'keypoint {keypoint!r} (joint {joint!r}) appears '
                                   f'{names.count(keypoint)} times in {names}')
        columns[j] = names.index(keypoint)
    return columns


def gather_joints(values: np.ndarray, keypoint_names: Sequence[str], fill: float) -> np.ndarray:
    """Reorder per-keypoint values into our joint order.

    Args:
        values: (F, K, ...) one entry per frame and keypoint (pixels, confidences, 3D points).
        keypoint_names: the K keypoint names, in column order.
        fill: value for joints no keypoint marks (NaN for positions, 0 for confidences).

    Returns:
        (F, 16, ...) float64 in ``JOINT_NAMES`` order.

    Raises:
        StereoMocapError: ``values`` has fewer than 2 dimensions or not K columns.
    """
    values = np.asarray(values, dtype=np.float64)
    names = list(keypoint_names)
    if values.ndim < 2 or values.shape[1] != len(names):
        raise StereoMocapError(f'values of shape {values.shape} must be (F, {len(names)}, ...) '
                               f'for {len(names)} keypoint names')
    columns = joint_columns(names)
    out = np.full((values.shape[0], NUM_JOINTS) + values.shape[2:], fill, dtype=np.float64)
    have = columns >= 0
    out[:, have] = values[:, columns[have]]
    return out
