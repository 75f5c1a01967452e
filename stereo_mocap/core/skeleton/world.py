"""The world frame when none is given: found from the person standing in the start pose.

The tracker works in a world frame with z up (the labelling's "upright", the search's headings
about the vertical, the published points and root pose). A rig whose pose in the world was
measured (``calibrate --world``: a board on the floor) gives it; without one the frame is
derived from the person, in two steps:

1. **Before anything is labelled** (``body_axis_world``): the person is found in the rig's
   own frame first. The blobs matched between the views and triangulated are one standing
   body, much taller than wide, so their principal axis is the body's long axis; its sign
   is the image's up (a camera is not mounted upside down). The labelling then sees an
   upright person whatever the camera's pitch and roll, without gravity. When the blobs are
   not elongated (fewer than a body, or not standing) the image's vertical stands in for
   the axis: a level camera.
2. **From the labelled person** (``world_from_standing``): up is the ankles -> head direction
   of the standing person, the origin the floor under the pelvis (the ankles' height less
   the skeleton's ankle height above the floor), x the facing direction (perpendicular to
   the hip and shoulder lines, horizontal). First from the first labelled frame, then once
   more, for good, from the median over the frames of the person model's calibration
   (``WorldFromPerson``), which the person holds still in the A-pose.

This assumes a person standing straight in the start pose (head above the ankles: a head
marker 3 cm in front of them tilts up by 1 deg) on a level floor.

Frames: points are metres in the left optical frame (x right, y down, z forward); a world pose
is ``world_from_left``: (3, 3) rotation and (3,) position with ``x_world = R x_left + t``.
"""

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX, Skeleton
from stereo_mocap.core.errors import StereoMocapError

J = JOINT_INDEX
#: The image's up in the left optical frame (image rows grow downwards).
IMAGE_UP = np.array([0.0, -1.0, 0.0])
#: A triangulated body is "standing" when its longest axis has this many times the variance
#: of the next (a standing adult's markers: about 8; arms spread in a T-pose: about 2.5).
_MIN_ELONGATION = 2.0
#: Joints the world cannot be derived without.
_NEEDED = ('head', 'l_ankle', 'r_ankle', 'l_hip', 'r_hip', 'pelvis')

WorldPose = tuple[np.ndarray, np.ndarray]


def world_from_axes(up: np.ndarray, forward: np.ndarray, origin: np.ndarray) -> WorldPose:
    """``world_from_left`` of a world whose axes and origin are given in the left frame.

    Args:
        up: (3,) the world's z axis, left optical frame (any length).
        forward: (3,) a direction whose part perpendicular to ``up`` is the world's x axis.
        origin: (3,) the world's origin, metres, left optical frame.

    Raises:
        StereoMocapError: ``forward`` is (nearly) parallel to ``up``.
    """
    z = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    x = np.asarray(forward, dtype=np.float64) - (np.dot(forward, z)) * z
    if not np.linalg.norm(x) > 1e-6:
        raise StereoMocapError('the facing direction is vertical: no world x axis')
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z])     # rows: the world axes in the left frame
    return rotation, -rotation @ np.asarray(origin, dtype=np.float64)


def image_upright_world() -> WorldPose:
    """A level camera's world: z the image's up, x the optical axis, origin the left camera."""
    return world_from_axes(IMAGE_UP, np.array([0.0, 0.0, 1.0]), np.zeros(3))


def body_axis_world(candidates: np.ndarray) -> WorldPose:
    """A provisional world from unlabelled triangulated markers of one standing person.

    Args:
        candidates: (M, 3) metres, left optical frame (NaN rows ignored).

    Returns:
        z along the candidates' principal axis (towards the image's up), or the image's up
        when they are not elongated; x towards the rig, horizontal; the origin below their
        median, at the height of the lowest.
    """
    points = np.asarray(candidates, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) < 3:
        return image_upright_world()
    centre = np.median(points, axis=0)
    variances, axes = np.linalg.eigh(np.cov((points - centre).T))
    up = IMAGE_UP
    if variances[2] > _MIN_ELONGATION * max(variances[1], 1e-12):
        up = axes[:, 2] if axes[:, 2] @ IMAGE_UP >= 0.0 else -axes[:, 2]
    lowest = float(np.min((points - centre) @ up))
    return world_from_axes(up, -centre, centre + lowest * up)


def world_from_standing(points: np.ndarray, skeleton: Skeleton) -> WorldPose:
    """The world frame from the labelled joints of a person standing in the start pose.

    Args:
        points: (F, 16, 3) or (16, 3) joints, metres, left optical frame, one row per frame
            (NaN where not measured); the median over the frames is used.
        skeleton: the person's skeleton (its ankle height above the floor in the rest pose
            puts the floor below the ankles).

    Returns:
        ``world_from_left``: z from the ankles' midpoint to the head, x the facing direction
        (from the hip and shoulder lines), origin on the floor under the pelvis.

    Raises:
        StereoMocapError: a joint it needs (head, ankles, hips, pelvis) was never measured.
    """
    samples = np.asarray(points, dtype=np.float64).reshape(-1, len(J), 3)
    seen = np.any(np.all(np.isfinite(samples), axis=2), axis=0)
    missing = [name for name in _NEEDED if not seen[J[name]]]
    if missing:
        raise StereoMocapError(
            f'cannot derive the world frame from the person: {", ".join(missing)} never '
            f'measured in both views (stand in the start pose with the whole body in both '
            f'images, or give the world pose: calibrate --world)')
    with np.errstate(invalid='ignore'):
        joint = np.nanmedian(np.where(np.all(np.isfinite(samples), axis=2)[..., None],
                                      samples, np.nan), axis=0)
    ankles = 0.5 * (joint[J['l_ankle']] + joint[J['r_ankle']])
    up = joint[J['head']] - ankles
    up /= np.linalg.norm(up)
    left = joint[J['l_hip']] - joint[J['r_hip']]
    if seen[J['l_shoulder']] and seen[J['r_shoulder']]:
        left = left + joint[J['l_shoulder']] - joint[J['r_shoulder']]
    forward = np.cross(left, up)
    rest = skeleton.rest_positions()
    ankle_height = 0.5 * (rest[J['l_ankle'], 2] + rest[J['r_ankle'], 2])
    floor = float(ankles @ up) - ankle_height
    pelvis = joint[J['pelvis']]
    return world_from_axes(up, forward, pelvis - (float(pelvis @ up) - floor) * up)


def describe_world(world_from_left: WorldPose) -> str:
    """The rig's height above the floor, pitch and roll in a world pose, as one phrase."""
    rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
    axis = rotation[:, 2]                    # the optical axis in the world
    pitch = np.degrees(np.arcsin(np.clip(-axis[2], -1.0, 1.0)))
    # Roll: the image's x axis out of the horizontal plane (+: its right side up).
    roll = np.degrees(np.arcsin(np.clip(rotation[2, 0], -1.0, 1.0)))
    return (f'left camera {position[2]:.2f} m above the floor, {pitch:.1f} deg down, roll '
            f'{roll:.1f} deg, {np.linalg.norm(position[:2]):.2f} m from the origin')


class WorldFromPerson:
    """The world frame derived from the person, as the skeleton tracker finds it.

    ``known`` is False until a person has been labelled; then ``pose`` comes from that first
    frame (``first``), and ``settle`` fixes it from the calibration frames (``add``). A
    settled world is kept for the rest of the session: the cameras did not move when the
    person's tracking restarts.
    """

    def __init__(self):
        self.pose: WorldPose = image_upright_world()
        self.known = False
        self.settled = False
        self.frames = 0
        self.problem: str | None = None
        self._samples: list[np.ndarray] = []

    def first(self, points_left: np.ndarray, skeleton: Skeleton, fallback: WorldPose) -> None:
        """The world from the first labelled frame's (16, 3) joints (left frame, metres).

        Without the joints it needs, ``fallback`` (the provisional world) stands in.
        """
        try:
            self.pose = world_from_standing(points_left, skeleton)
        except StereoMocapError as error:
            self.pose, self.problem = fallback, str(error)
        self.known = True

    def add(self, points_left: np.ndarray) -> None:
        """One calibration frame's (16, 3) joints measured in both views (NaN elsewhere)."""
        if not self.settled:
            self._samples.append(np.array(points_left, dtype=np.float64))

    def settle(self, skeleton: Skeleton) -> None:
        """Fix the world from the calibration frames (the median of each joint).

        Without the joints it needs, the first frame's world is kept (``problem`` says why).
        """
        self.frames = len(self._samples)
        try:
            self.pose = world_from_standing(np.stack(self._samples), skeleton)
            self.problem = None
        except (StereoMocapError, ValueError) as error:
            self.problem = str(error)
        self._samples = []
        self.known = self.settled = True

    def restart(self) -> None:
        """Forget the samples of an unfinished calibration (a settled world stays)."""
        self._samples = []

    def describe(self) -> str:
        """Where the world frame stands, as one sentence for the log."""
        if not self.known:
            return 'not known yet: waiting to label the person in the start pose'
        how = ('from the person\'s start pose over the calibration\'s '
               f'{self.frames} frames' if self.settled
               else 'from the person\'s first labelled frame (refined once the person is '
                    'calibrated)')
        note = f'; {self.problem}' if self.problem else ''
        return (f'derived {how} (z: ankles -> head, origin: the floor under the pelvis, x: '
                f'the facing direction): {describe_world(self.pose)}{note}')
