"""The body's volume: one capsule per segment, and which joints it hides from a camera.

A segment is a capsule (a cylinder with round ends) about the line between its two joints.
The radii are those of a typical 1.75 m adult, scaled with the person's size; the synthetic
renderer draws the body with them and the skeleton tracker predicts self-occlusion with them.
"""

import numpy as np

from stereo_mocap.core.body.skeleton import (
    DEFAULT_BODY_HEIGHT_M,
    JOINT_NAMES,
    NUM_JOINTS,
    SEGMENTS,
    Skeleton,
)

# Capsule radius (m, for a 1.75 m person) of the segment ending at each joint.
_SEGMENT_RADIUS_M = {
    'chest': 0.085, 'neck': 0.09, 'head': 0.085,
    'r_shoulder': 0.05, 'r_elbow': 0.042, 'r_wrist': 0.035,
    'l_shoulder': 0.05, 'l_elbow': 0.042, 'l_wrist': 0.035,
    'r_hip': 0.07, 'r_knee': 0.065, 'r_ankle': 0.048,
    'l_hip': 0.07, 'l_knee': 0.065, 'l_ankle': 0.048,
}
_SEG_A = np.array([a for a, _ in SEGMENTS])
_SEG_B = np.array([b for _, b in SEGMENTS])
# (16, 15) bool: segment s meets joint j (its own segments never hide its marker: the marker
# sits on their skin).
_TOUCHES = (_SEG_A[None, :] == np.arange(NUM_JOINTS)[:, None]) | (
    _SEG_B[None, :] == np.arange(NUM_JOINTS)[:, None])


def segment_radii(skeleton: Skeleton, scale: float = 1.0) -> np.ndarray:
    """(15,) capsule radii in metres, in ``SEGMENTS`` order, for this person's size.

    The defaults are for a 1.75 m person; they scale with the skeleton's total bone length.
    """
    default = Skeleton.from_height(DEFAULT_BODY_HEIGHT_M)
    size = skeleton.bone_lengths.sum() / default.bone_lengths.sum()
    return np.array([_SEGMENT_RADIUS_M[JOINT_NAMES[child]] * scale * size
                     for _, child in SEGMENTS])


def hidden_by_body(camera_centre: np.ndarray, joints: np.ndarray,
                   radii: np.ndarray) -> np.ndarray:
    """(16,) bool: a capsule lies across the line of sight from the camera to the joint.

    The test is the distance between each segment's axis and the sight line (camera centre
    to joint, the last ``radius`` before the joint excluded), against the capsule's radius:
    exact for the capsule's body and end caps.

    Args:
        camera_centre: (3,) metres, the frame of ``joints``.
        joints: (16, 3) joint positions, metres.
        radii: (15,) capsule radii, metres (``segment_radii``).
    """
    a = joints[_SEG_A][None, :, :]                     # (1, 15, 3) segment starts
    u = (joints[_SEG_B] - joints[_SEG_A])[None, :, :]  # (1, 15, 3)
    p = camera_centre[None, None, :]
    v = (joints - camera_centre)[:, None, :]           # (16, 1, 3) sight lines
    w = p - a
    uu = np.sum(u * u, axis=-1)
    vv = np.sum(v * v, axis=-1)
    uv = np.sum(u * v, axis=-1)
    uw = np.sum(u * w, axis=-1)
    vw = np.sum(v * w, axis=-1)
    denominator = uu * vv - uv * uv
    with np.errstate(divide='ignore', invalid='ignore'):
        s = np.where(denominator > 1e-12, (vv * uw - uv * vw) / denominator, 0.0)
    s = np.clip(s, 0.0, 1.0)
    # Stop the sight line short of the joint by the capsule radius (its own skin).
    t_max = np.clip(1.0 - radii[None, :] / np.sqrt(vv), 0.0, 1.0)
    t = np.clip((uv * s - vw) / vv, 0.0, t_max)
    # Minimising |w + t v - s u|^2 (w = camera - a): re-solve s for the clamped t, then
    # clamp again: the closest pair of points of the two segments.
    s = np.clip((uw + uv * t) / np.where(uu > 0, uu, 1.0), 0.0, 1.0)
    gap = (p + t[..., None] * v) - (a + s[..., None] * u)
    distance = np.linalg.norm(gap, axis=-1)
    return np.any((distance < radii[None, :]) & ~_TOUCHES, axis=1)
