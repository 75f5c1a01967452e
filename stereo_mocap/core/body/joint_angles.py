"""Hierarchical joint rotations from 3D joint positions: the paper's eqs. 9-14, done better.

The paper (Wei, Dong & Shen 2011, eqs. 9-14; ``shared/design/method.md`` section 5) gives each
segment two angles from ``atan``/``asin`` of coordinate ratios, with twist 0. Here every angle
comes from ``atan2`` (the quadrant is never lost: a 180 deg turn, an arm overhead or behind the
back come out right), every angle is wrapped to (-pi, pi], and the twist of a limb is recovered
from the plane of its two segments whenever the limb is bent.

Degrees of freedom (``DOF_NAMES``, radians, 21 in all). A joint with several DOF is an
intrinsic Euler chain about its own moving axes, in the order listed:
``R = R_a(theta_1) @ R_b(theta_2) @ R_c(theta_3)``, and the rotation ``R`` is the joint's frame
relative to its parent's (the skeleton's convention: ``G_child = G_parent @ R_child``, and a
joint's rotation moves its children). The axes are the body axes of the T-pose rest pose,
x forward, y left, z up; every DOF is 0 at rest.

============ ================================ ==================================================
joint        DOF (chain order)                meaning at rest, sign
============ ================================ ==================================================
chest        chest_y, chest_x, chest_z        forward bend (+ leans forward), side bend (+ to
                                              the right), twist about the spine (+ turns left);
                                              a rigid fit of chest, neck and shoulders
neck         neck_y, neck_x                   head direction (+ nods forward, + tilts right);
                                              twist 0, as in the paper (the head is one point)
r_shoulder   r_shoulder_x, _z, _y             abduction about x (- raises the right arm), then
                                              about z (+ swings it forward), then twist about
                                              the upper arm's own y axis
r_elbow      r_elbow_z                        flexion, + bends the forearm forward
l_shoulder   l_shoulder_x, _z, _y             abduction about x (+ raises the left arm, -pi/2
                                              hangs it down), then about z (- swings it
                                              forward), then twist about the upper arm's y axis
l_elbow      l_elbow_z                        flexion, - bends the forearm forward
r_hip, l_hip <side>_hip_y, _x, _z             flexion (- swings the thigh forward), abduction
                                              (+ moves the thigh to the left), twist about the
                                              thigh's own z axis
r_knee,      <side>_knee_y                    flexion, + bends the shank backwards
l_knee
============ ================================ ==================================================

The signs are those of ``scene.motions`` (right-handed rotations about the joint's axes), so the
procedural ground truth is exactly representable. The pelvis (root) has no DOF: its position and
full orientation are the root pose. Head, wrists and ankles are leaves and have no DOF (their
rotations are the identity, because no marker hangs below them).

Why these orders. The last axis of each limb chain is the limb's own axis (y along the arm, z
along the thigh), so the twist is a single DOF that can be held on its own. A Tait-Bryan chain
is singular where its middle angle is +-pi/2, which is where the limb points along the chain's
first axis: for the shoulders (x first) that is the arm straight forward or straight back,
rarer than the alternatives (z first would be singular with the arm hanging down, the most
common pose; the y-x-y Euler order of the ground truth's ``Ry @ Rx`` is singular in the T-pose
itself); for the hips (y first) the thigh straight out to the side; for the chest (y first) a
side bend of 90 deg. At a singularity the first angle is held and the last absorbs the rest, so
the recomposed rotation stays exact; the angles themselves jump there.

Twist and hinge. With the elbow a 1-DOF hinge about its z axis, the forearm lies in the plane
normal to that axis, so the arm plane (upper arm x forearm) fixes the elbow's z axis in the
world, and with the upper arm direction the shoulder's full frame. The sign is fixed by
anatomy: the hinge angle is taken in the flexion direction (forearm forward, shank backward), so
``r_elbow_z``, ``r_knee_y``, ``l_knee_y`` lie in [0, pi) and ``l_elbow_z`` in (-pi, 0] whenever
the plane is used. When the limb is within ``twist_min_bend_rad`` of straight the plane is
noise, so the twist is held at its last value (flagged PREDICTED: the data are there but do not
determine it), the other two angles aim the limb at its child, and the hinge angle is the
forearm's angle in the held frame (it may then be slightly negative, hyperextension). Then
the limb's end is fitted, not reproduced: it lies within ``2 |v| sin(bend / 2)`` of the measured
point, |v| the lower segment's length (at most 4.4 cm for a 25.5 cm forearm at the default
10 deg); every other joint, and a bent limb's end, is reproduced exactly.

Frames. Each non-leaf joint's global frame is built from positions *relative to its rest
frame*, so any rest geometry of the skeleton gives the identity at rest (provided a limb bent at
rest is bent in its flexion direction, or less than the twist threshold; a rest pose that puts a
hinge axis within 20 deg of its upper segment, such as arms hanging down with the elbow axis z,
cannot bend that limb and is refused):

- pelvis and chest are rigid bodies (the joint and its children): their frame is the best-fit
  rotation (Kabsch) taking the rest offsets of the available members onto the measured points.
  Any 3 non-collinear members suffice; a missing member's position is then filled in from the
  fit (flagged PREDICTED) for the joints below it;
- neck: the two angles that aim the rest head offset at the measured head;
- shoulders and hips: the upper segment's direction and the hinge axis from the segment plane.
  For a rest pose whose limbs are not perpendicular to their hinge axes (a BVH rest pose with
  splayed legs) the hinge axis is solved from its fixed angles to both segments, so forward
  kinematics still reproduces the points.

The local rotation ``R_j = G_parent.T @ G_j`` is decomposed into the DOF angles and recomposed;
the recomposed rotation is what ``SkeletonPose.local_rotations`` holds and what forward
kinematics and the URDF (``body.urdf``) use.

Per-DOF state. A DOF is TRACKED when every point it was computed from is TRACKED, PREDICTED when
any of them was predicted (by the tracker, or filled in from a rigid fit here), LOST when it is
held because a point it needs is missing (state LOST or a non-finite coordinate). Held values
are the last computed ones, 0 (rest) before the first. No NaN reaches an output.

Solver state. ``JointAngleSolver`` keeps, between frames, the last value of every DOF and the
last root pose; ``reset()`` returns them to the rest pose (call it when the tracked person
changes or tracking restarts).
"""

import math
from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.rotations import (
    best_fit_rotation,
    euler_to_matrix,
    matrix_to_quaternion,
)
from stereo_mocap.core.body.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    PARENTS,
    Skeleton,
)
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState

# Euler chain of each joint, in JOINT_NAMES order ('' = no DOF: the root and the leaves).
JOINT_AXES: tuple[str, ...] = (
    '',                       # pelvis: root pose, no DOF
    'yxz', 'yx', '',          # chest, neck, head
    'xzy', 'z', '',           # r_shoulder, r_elbow, r_wrist
    'xzy', 'z', '',           # l_shoulder, l_elbow, l_wrist
    'yxz', 'y', '',           # r_hip, r_knee, r_ankle
    'yxz', 'y', '',           # l_hip, l_knee, l_ankle
)

DOF_NAMES: tuple[str, ...] = (
    'chest_y', 'chest_x', 'chest_z',
    'neck_y', 'neck_x',
    'r_shoulder_x', 'r_shoulder_z', 'r_shoulder_y', 'r_elbow_z',
    'l_shoulder_x', 'l_shoulder_z', 'l_shoulder_y', 'l_elbow_z',
    'r_hip_y', 'r_hip_x', 'r_hip_z', 'r_knee_y',
    'l_hip_y', 'l_hip_x', 'l_hip_z', 'l_knee_y',
)
NUM_DOFS = len(DOF_NAMES)
DOF_INDEX: dict[str, int] = {name: i for i, name in enumerate(DOF_NAMES)}


def _joint_dof_slices() -> tuple[slice, ...]:
    slices, start = [], 0
    for name, axes in zip(JOINT_NAMES, JOINT_AXES, strict=True):
        slices.append(slice(start, start + len(axes)))
        if tuple(DOF_NAMES[start:start + len(axes)]) != tuple(f'{name}_{a}' for a in axes):
            raise AssertionError('DOF_NAMES and JOINT_AXES disagree')  # a programming error
        start += len(axes)
    return tuple(slices)


# JOINT_DOF_SLICES[j]: the entries of a DOF vector that belong to joint j (empty if none).
JOINT_DOF_SLICES: tuple[slice, ...] = _joint_dof_slices()

# The limb chains: (upper joint, hinge joint, end, hinge axis, flexion sign). The flexion sign
# makes ``sign * axis`` the axis about which a positive rotation is anatomical flexion (forearm
# forward, shank backward), following scene.motions: left elbow -z, right elbow +z, knees +y.
_LIMBS: tuple[tuple[str, str, str, str, float], ...] = (
    ('r_shoulder', 'r_elbow', 'r_wrist', 'z', 1.0),
    ('l_shoulder', 'l_elbow', 'l_wrist', 'z', -1.0),
    ('r_hip', 'r_knee', 'r_ankle', 'y', 1.0),
    ('l_hip', 'l_knee', 'l_ankle', 'y', 1.0),
)

# Twist from the limb plane only above this bend. On the procedural motions with 5 mm of
# Gaussian noise per coordinate, raising it from 5 to 10 deg cuts the 95th percentile hip
# error from 28 to 17 deg (the knee is often nearly straight), shoulders stay at about 21 deg.
DEFAULT_TWIST_MIN_BEND_RAD = math.radians(10.0)

_AXIS = {'x': 0, 'y': 1, 'z': 2}
_EYE = np.eye(3)
_TRACKED = int(TrackState.TRACKED)
_PREDICTED = int(TrackState.PREDICTED)
_LOST = int(TrackState.LOST)
# Below this |cos(middle angle)| a Tait-Bryan chain is in gimbal lock: hold the first angle.
_GIMBAL_EPS = 1e-9
# Vectors shorter than this (metres, or unit-vector residuals) carry no direction.
_TINY = 1e-12
# A hinge closer than this to its upper segment's rest direction cannot bend the limb.
_MIN_HINGE_TO_SEGMENT_RAD = math.radians(20.0)


@dataclass(frozen=True, eq=False)
class SkeletonPose:
    """One frame of joint angles, the output of ``JointAngleSolver.solve``.

    All arrays are read-only and finite.

    Attributes:
        root_position: (3,) metres, the pelvis position in the world frame (z up).
        root_orientation: (4,) unit quaternion (x, y, z, w), w >= 0: the pelvis frame in the
            world frame.
        dof_positions: (21,) radians in (-pi, pi], in ``DOF_NAMES`` order.
        dof_states: (21,) uint8 ``TrackState`` values, one per DOF.
        local_rotations: (16, 3, 3) entry 0 the pelvis orientation in the world, entry j the
            recomposed rotation of joint j in its parent's frame (identity for the leaves), so
            ``skeleton.forward_kinematics(root_position, local_rotations)`` gives the fitted
            joint positions.
        joint_quaternions: (16, 4) the same rotations as quaternions (x, y, z, w), w >= 0.
        root_state: ``TrackState`` value of the root pose: the worse of its position's and its
            orientation's (LOST if either is held).
    """

    root_position: np.ndarray
    root_orientation: np.ndarray
    dof_positions: np.ndarray
    dof_states: np.ndarray
    local_rotations: np.ndarray
    joint_quaternions: np.ndarray
    root_state: int


def dofs_to_local_rotations(dof_positions: np.ndarray) -> np.ndarray:
    """Local rotations of the 16 joints from DOF values (the solver's recomposition).

    Args:
        dof_positions: (..., 21) radians in ``DOF_NAMES`` order.

    Returns:
        (..., 16, 3, 3) each joint's rotation in its parent's frame; the identity for the root
        (whose orientation is the root pose, not a DOF) and for the leaves.
    """
    dofs = np.asarray(dof_positions, dtype=np.float64)
    if dofs.shape[-1:] != (NUM_DOFS,):
        raise StereoMocapError(f'expected (..., {NUM_DOFS}) DOF values, got {dofs.shape}')
    out = np.broadcast_to(np.eye(3), dofs.shape[:-1] + (NUM_JOINTS, 3, 3)).copy()
    for j, axes in enumerate(JOINT_AXES):
        if axes:
            out[..., j, :, :] = euler_to_matrix(dofs[..., JOINT_DOF_SLICES[j]], axes)
    return out


def _wrap(angle: float) -> float:
    """Wrap an angle (rad) to (-pi, pi]."""
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


def _rot(axis: int, angle: float) -> np.ndarray:
    """(3, 3) rotation about principal axis 0/1/2 (scalar version of axis_rotation)."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == 0:
        return np.array(((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c)))
    if axis == 1:
        return np.array(((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c)))
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def _chain(axes: str, angles) -> np.ndarray:
    """(3, 3) intrinsic Euler chain ``R_a(t1) @ R_b(t2) @ ...``."""
    out = _EYE
    for axis, angle in zip(axes, angles, strict=True):
        out = out @ _rot(_AXIS[axis], angle)
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross costs ~40 us per call on 3-vectors)."""
    return np.array((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]))


def _frame(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray | None:
    """(3, 3) orthonormal frame, columns: primary, secondary made orthogonal, their cross."""
    n1 = np.linalg.norm(primary)
    if n1 < _TINY:
        return None
    e1 = primary / n1
    e2 = secondary - (secondary @ e1) * e1
    n2 = np.linalg.norm(e2)
    if n2 < _TINY:
        return None
    e2 = e2 / n2
    return np.column_stack((e1, e2, _cross(e1, e2)))


def _decompose_tait_bryan(rotation: np.ndarray, axes: str, held_first: float) -> list[float]:
    """Angles (t1, t2, t3), rad, with ``R_a(t1) R_b(t2) R_c(t3) = rotation``, |t2| <= pi/2.

    Args:
        rotation: (3, 3) proper rotation.
        axes: three distinct axis letters, e.g. ``'xzy'``.
        held_first: the first angle to keep in gimbal lock (|cos t2| ~ 0), where only t1 + t3
            or t1 - t3 is defined.

    Returns:
        The three angles, each wrapped to (-pi, pi]; recomposing them gives ``rotation`` to
        rounding even in gimbal lock, because t3 is solved after t1 and t2.
    """
    i, j, k = (_AXIS[a] for a in axes)
    # +1 for a cyclic order (xyz, yzx, zxy), -1 for an anti-cyclic one.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    m = rotation
    cos2 = math.hypot(m[i, i], m[i, j])
    t2 = math.atan2(sign * m[i, k], cos2)
    t1 = math.atan2(-sign * m[j, k], m[k, k]) if cos2 > _GIMBAL_EPS else held_first
    rest = _rot(j, t2).T @ _rot(i, t1).T @ m  # = R_c(t3)
    p, q = (k + 1) % 3, (k + 2) % 3
    t3 = math.atan2(rest[q, p], rest[p, p])
    return [_wrap(t1), _wrap(t2), _wrap(t3)]


def _signed_angle(axis: np.ndarray, a: np.ndarray, b: np.ndarray) -> float | None:
    """Angle (rad) of the rotation about unit ``axis`` taking a's projection onto b's."""
    s = axis @ _cross(a, b)
    c = a @ b - (axis @ a) * (axis @ b)
    if math.hypot(s, c) < _TINY:
        return None
    return math.atan2(s, c)


def _aim(axes: str, rest_dir: np.ndarray, target_dir: np.ndarray, held: tuple[float, float]
         ) -> tuple[float, float]:
    """Two angles (t1, t2), rad, with ``R_a(t1) @ R_b(t2) @ rest_dir = target_dir``.

    Of the two solutions the one with t2 nearest 0 is taken (for a rest direction
    perpendicular to b, |t2| <= pi/2, the same branch as ``_decompose_tait_bryan``).

    Args:
        axes: two distinct axis letters (a, b).
        rest_dir: (3,) unit vector, the direction at t1 = t2 = 0.
        target_dir: (3,) unit vector.
        held: (t1, t2) to keep where an angle has no effect or is undetermined (gimbal lock).

    Returns:
        (t1, t2) wrapped to (-pi, pi].
    """
    i1, i2 = _AXIS[axes[0]], _AXIS[axes[1]]
    e2 = _EYE[i2]
    q = _cross(e2, _EYE[i1])
    # R_b(t2) turns the component of rest_dir across b; its a-component becomes
    # rho cos(t2 + phi), which must equal the target's a-component.
    r_p, r_q = rest_dir[i1], rest_dir @ q
    rho = math.hypot(r_p, r_q)
    if rho < _TINY:
        t2 = held[1]
    else:
        phi = math.atan2(r_q, r_p)
        c = min(1.0, max(-1.0, target_dir[i1] / rho))
        alpha = math.atan2(math.sqrt(1.0 - c * c), c)
        t2 = min(_wrap(alpha - phi), _wrap(-alpha - phi), key=abs)
    swung = _rot(i2, t2) @ rest_dir
    t1 = _signed_angle(_EYE[i1], swung, target_dir)
    return (_wrap(held[0] if t1 is None else t1), _wrap(t2))


def _worst(*states: int) -> int:
    """Combine point/frame states: LOST if any is LOST, else PREDICTED if any, else TRACKED."""
    if _LOST in states:
        return _LOST
    return _PREDICTED if _PREDICTED in states else _TRACKED


class _Limb:
    """Precomputed rest geometry of one limb chain (upper joint j, hinge joint c, end g)."""

    def __init__(self, skeleton: Skeleton, upper: str, hinge: str, end: str, axis: str,
                 flex_sign: float):
        self.j, self.c, self.g = JOINT_INDEX[upper], JOINT_INDEX[hinge], JOINT_INDEX[end]
        self.parent = PARENTS[self.j]
        self.axes = JOINT_AXES[self.j]
        self.dofs = JOINT_DOF_SLICES[self.j]
        self.hinge_dof = JOINT_DOF_SLICES[self.c].start
        self.hinge_axis = _EYE[_AXIS[axis]]
        self.upper_rest = skeleton.offsets[self.c] / np.linalg.norm(skeleton.offsets[self.c])
        self.lower_rest = skeleton.offsets[self.g].copy()
        flex_axis = flex_sign * self.hinge_axis
        self.alpha = float(flex_axis @ self.upper_rest)
        self.beta = float(flex_axis @ self.lower_rest / np.linalg.norm(self.lower_rest))
        if abs(self.alpha) > math.cos(_MIN_HINGE_TO_SEGMENT_RAD):
            raise StereoMocapError(
                f'the skeleton\'s rest pose puts the {hinge} hinge axis ({axis}) within '
                f'{math.degrees(_MIN_HINGE_TO_SEGMENT_RAD):.0f} deg of the {upper}-{hinge} '
                f'segment, so the hinge cannot bend the limb: the joint-angle model needs a '
                f'T-pose-like rest pose (arms sideways, legs down)')
        # G_j = F(u, A) @ F(u0, f).T maps the rest (segment, flexion axis) pair onto the
        # measured one; F(u0, f) is fixed.
        self.rest_frame_t = _frame(self.upper_rest, flex_axis).T


class JointAngleSolver:
    """Joint angles (``DOF_NAMES``) and the root pose from 16 joint positions, frame by frame.

    State kept between frames: the last value of each DOF and the last root pose, held while
    the points they need are missing (and the limb twists while the limb is straight). Call
    ``reset()`` to forget them. Assigning ``skeleton`` (e.g. once the person's bone lengths are
    measured) switches the rest geometry and keeps the held values.

    Args:
        skeleton: the person; its rest offsets define the rest frames (all DOF 0).
        twist_min_bend_rad: a limb bent less than this (angle between its two segments, rad)
            keeps its last twist, because the plane of a nearly straight limb is noise.
    """

    def __init__(self, skeleton: Skeleton,
                 twist_min_bend_rad: float = DEFAULT_TWIST_MIN_BEND_RAD):
        if not 0.0 <= twist_min_bend_rad < math.pi / 2:
            raise StereoMocapError(
                f'twist_min_bend_rad must be in [0, pi/2) radians, got {twist_min_bend_rad!r}')
        self.twist_min_bend_rad = float(twist_min_bend_rad)
        self.skeleton = skeleton
        self.reset()

    @property
    def skeleton(self) -> Skeleton:
        """The person's skeleton: its rest offsets define the rest frames (all DOF 0)."""
        return self._skeleton

    @skeleton.setter
    def skeleton(self, skeleton: Skeleton) -> None:
        # Everything derived from the rest geometry is recomputed here, so a new skeleton
        # takes effect in the next solve().
        limbs = tuple(_Limb(skeleton, *spec) for spec in _LIMBS)
        self._skeleton = skeleton
        self._limbs = limbs
        # Rigid bodies (pelvis and chest, each with its children): member indices, rest
        # coordinates in the joint's frame, and which member subsets fix a rotation.
        self._rigid = {}
        for j in (JOINT_INDEX['pelvis'], JOINT_INDEX['chest']):
            members = np.array([j] + [c for c, p in enumerate(PARENTS) if p == j])
            rest = np.zeros((members.size, 3))
            rest[1:] = skeleton.offsets[members[1:]]
            self._rigid[j] = (members, rest, self._usable_subsets(rest))
        neck, head = JOINT_INDEX['neck'], JOINT_INDEX['head']
        self._head_rest = skeleton.offsets[head] / np.linalg.norm(skeleton.offsets[head])
        self._neck, self._head = neck, head

    @staticmethod
    def _usable_subsets(rest: np.ndarray) -> dict[tuple[bool, ...], bool]:
        """For every subset of a rigid body's members: do they fix its rotation?"""
        out = {}
        for bits in range(1 << len(rest)):
            mask = tuple(bool(bits >> m & 1) for m in range(len(rest)))
            points = rest[list(mask)]
            ok = False
            if len(points) >= 3:
                centred = points - points.mean(axis=0)
                singular = np.linalg.svd(centred, compute_uv=False)
                # Collinear members (e.g. neck and both shoulders) leave a rotation free.
                ok = bool(singular[1] > 1e-3 * singular[0])
            out[mask] = ok
        return out

    def reset(self) -> None:
        """Forget the held values: every DOF 0 (rest), the root at rest above the origin."""
        self._dofs = np.zeros(NUM_DOFS)
        self._root_position = np.array([0.0, 0.0, self.skeleton.pelvis_height])
        self._root_rotation = np.eye(3)

    def hold(self, dof_positions: np.ndarray) -> None:
        """Set the values held for DOF whose points are missing (e.g. a prediction).

        Args:
            dof_positions: (21,) radians, ``DOF_NAMES`` order.
        """
        dofs = np.asarray(dof_positions, dtype=np.float64)
        if dofs.shape != (NUM_DOFS,) or not np.all(np.isfinite(dofs)):
            raise StereoMocapError(f'hold needs {NUM_DOFS} finite DOF values, got {dofs.shape}')
        self._dofs = dofs.copy()

    def _fit_rigid(self, j: int, pos: np.ndarray, state: np.ndarray
                   ) -> tuple[np.ndarray | None, int]:
        """Frame of rigid body j from its available members; fills in the missing ones.

        Args:
            j: pelvis or chest index.
            pos: (16, 3) metres, world; missing members' rows are overwritten with the fit.
            state: (16,) point states (LOST = missing); filled members become PREDICTED.

        Returns:
            (3, 3) the joint's global frame G_j, or None if too few members are usable, and
            the frame's state.
        """
        members, rest, usable_subsets = self._rigid[j]
        available = state[members] != _LOST
        if not usable_subsets[tuple(available.tolist())]:
            return None, _LOST
        source = rest[available]
        target = pos[members[available]]
        source_centre, target_centre = source.mean(axis=0), target.mean(axis=0)
        rotation = best_fit_rotation(source - source_centre, target - target_centre)
        frame_state = _worst(*state[members[available]].tolist())
        for m, rest_m in zip(members[~available], rest[~available], strict=True):
            pos[m] = target_centre + rotation @ (rest_m - source_centre)
            state[m] = _PREDICTED
        return rotation, frame_state

    def _solve_limb(self, limb: _Limb, parent_frame: np.ndarray | None, parent_state: int,
                    pos: np.ndarray, state: np.ndarray, dofs: np.ndarray,
                    dof_states: np.ndarray) -> None:
        """Upper joint (3 DOF) and hinge (1 DOF) of one limb; updates dofs/dof_states."""
        j, c, g = limb.j, limb.c, limb.g
        upper = pos[c] - pos[j] if state[j] != _LOST and state[c] != _LOST else None
        lower = pos[g] - pos[c] if upper is not None and state[g] != _LOST else None
        upper_len = 0.0 if upper is None else float(np.linalg.norm(upper))
        lower_len = 0.0 if lower is None else float(np.linalg.norm(lower))
        if upper_len < _TINY:
            return  # everything held, LOST
        u = upper / upper_len
        bend = 0.0
        if lower_len >= _TINY:
            v = lower / lower_len
            normal = _cross(u, v)
            sin_bend = float(np.linalg.norm(normal))
            bend = math.atan2(sin_bend, float(u @ v))
        else:
            lower = None
        points_state = _worst(state[j], state[c], *(() if lower is None else (state[g],)))
        frame = None  # the upper joint's global frame G_j, when known this frame
        if lower is not None and bend > max(self.twist_min_bend_rad, 1e-6):
            # Hinge axis A (world): fixed angles to both segments (A.u = alpha, A.v = beta),
            # on the flexion side (A . (u x v) > 0). In a T-pose rest alpha = beta = 0 and A
            # is simply the unit normal of the limb's plane.
            gamma = float(u @ v)
            den = sin_bend * sin_bend
            c1 = (limb.alpha - gamma * limb.beta) / den
            c2 = (limb.beta - gamma * limb.alpha) / den
            c3 = math.sqrt(max(0.0, 1.0 - (c1 * c1 + c2 * c2 + 2.0 * gamma * c1 * c2)))
            hinge_world = c1 * u + c2 * v + c3 * normal / sin_bend
            frame = _frame(u, hinge_world)
        if frame is not None:
            frame = frame @ limb.rest_frame_t
            if parent_frame is not None:
                angles = _decompose_tait_bryan(parent_frame.T @ frame, limb.axes,
                                               held_first=float(dofs[limb.dofs.start]))
                dofs[limb.dofs] = angles
                dof_states[limb.dofs] = _worst(parent_state, points_state)
                frame = parent_frame @ _chain(limb.axes, angles)  # the recomposed frame
        elif parent_frame is not None:
            # Straight limb (or its end missing): keep the twist, aim the segment.
            held = dofs[limb.dofs]
            twist_axis = _AXIS[limb.axes[2]]
            rest_dir = _rot(twist_axis, float(held[2])) @ limb.upper_rest
            t1, t2 = _aim(limb.axes[:2], rest_dir, parent_frame.T @ u,
                          (float(held[0]), float(held[1])))
            dofs[limb.dofs.start] = t1
            dofs[limb.dofs.start + 1] = t2
            dof_states[limb.dofs.start:limb.dofs.start + 2] = _worst(parent_state,
                                                                     state[j], state[c])
            # A held twist with the data present is an estimate, not a loss.
            dof_states[limb.dofs.start + 2] = _LOST if lower is None else _PREDICTED
            frame = parent_frame @ _chain(limb.axes, (t1, t2, float(held[2])))
        if frame is None or lower is None:
            return  # hinge held, LOST
        angle = _signed_angle(limb.hinge_axis, limb.lower_rest, frame.T @ lower)
        if angle is not None:
            dofs[limb.hinge_dof] = _wrap(angle)
            dof_states[limb.hinge_dof] = points_state

    def solve(self, points: np.ndarray, states: np.ndarray) -> SkeletonPose:
        """Joint angles and root pose of one frame.

        Args:
            points: (16, 3) joint positions, metres, world frame (z up), ``JOINT_NAMES`` order.
                Rows may be NaN where a joint is lost.
            states: (16,) ``TrackState`` values; a LOST joint is not used whatever its
                coordinates.

        Returns:
            The frame's ``SkeletonPose``. DOF whose points are missing keep their last values
            (flagged LOST); so does the root pose.
        """
        pos = np.array(points, dtype=np.float64)
        state = np.array(states).astype(np.int64)
        if pos.shape != (NUM_JOINTS, 3) or state.shape != (NUM_JOINTS,):
            raise StereoMocapError(
                f'solve needs points ({NUM_JOINTS}, 3) and states ({NUM_JOINTS},), got '
                f'{pos.shape} and {state.shape}')
        if state.min() < 0 or state.max() > 2:
            raise StereoMocapError(f'states must be TrackState values, got {state.tolist()}')
        state[~np.all(np.isfinite(pos), axis=1)] = _LOST
        dofs = self._dofs.copy()
        dof_states = np.full(NUM_DOFS, _LOST, dtype=np.uint8)

        pelvis_frame, pelvis_state = self._fit_rigid(0, pos, state)
        if pelvis_frame is not None:
            self._root_rotation = pelvis_frame
        if state[0] != _LOST:  # measured, or filled in from the pelvis fit
            self._root_position = pos[0].copy()
        root_state = _worst(pelvis_state, int(state[0]))

        chest = JOINT_INDEX['chest']
        chest_frame, chest_state = self._fit_rigid(chest, pos, state)
        if pelvis_frame is not None and chest_frame is not None:
            sl = JOINT_DOF_SLICES[chest]
            dofs[sl] = _decompose_tait_bryan(pelvis_frame.T @ chest_frame, JOINT_AXES[chest],
                                             held_first=float(dofs[sl.start]))
            dof_states[sl] = _worst(pelvis_state, chest_state)

        neck, head = self._neck, self._head
        if chest_frame is not None and state[neck] != _LOST and state[head] != _LOST:
            head_vec = chest_frame.T @ (pos[head] - pos[neck])
            norm = float(np.linalg.norm(head_vec))
            if norm >= _TINY:
                sl = JOINT_DOF_SLICES[neck]
                dofs[sl] = _aim(JOINT_AXES[neck], self._head_rest, head_vec / norm,
                                (float(dofs[sl.start]), float(dofs[sl.start + 1])))
                dof_states[sl] = _worst(chest_state, state[neck], state[head])

        for limb in self._limbs:
            parent_frame, parent_state = ((pelvis_frame, pelvis_state) if limb.parent == 0
                                          else (chest_frame, chest_state))
            self._solve_limb(limb, parent_frame, parent_state, pos, state, dofs, dof_states)

        self._dofs = dofs
        local = np.empty((NUM_JOINTS, 3, 3))
        local[0] = self._root_rotation
        for j in range(1, NUM_JOINTS):
            local[j] = _chain(JOINT_AXES[j], dofs[JOINT_DOF_SLICES[j]])
        quaternions = matrix_to_quaternion(local)
        out = (self._root_position.copy(), quaternions[0].copy(), dofs.copy(), dof_states,
               local, quaternions)
        for array in out:
            array.setflags(write=False)
        return SkeletonPose(*out, root_state=int(root_state))
