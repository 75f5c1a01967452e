"""The built-in synthetic stereo scene: a marker-suit person in front of a calibrated rig.

This is the embedded default that every later feature runs, is tested and is measured on:
a motion (procedural or BVH) drives the 16-joint skeleton, two cameras render it, and each
frame comes with exact ground truth.

World frame (REP 103, z up, metres): the floor is z = 0 and the person starts at the origin
facing +x. The rig stands ``distance_m`` away on the +x axis, looking back along -x at
``camera_height_m``; the left camera is on the viewer's left (world -y), the right camera
``baseline_m`` to its right. So a person facing the rig shows their left side on the image's
right, as a real camera sees them.

A realistic session (``SceneConfig.realistic``, ``scene.session``) changes three things: the
person keeps their real travel (``bvh_placement='travel'``), one fixed rig is placed once
from the whole clip so that it stays in view (``rig_placement='fit'``), and the clip starts
with a calibration A-pose (``calibration_hold_s``, ``calibration_blend_s``).
"""

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.body.skeleton import JOINT_INDEX, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.scene.motions import MOTIONS, MotionClip, make_motion
from stereo_mocap.core.scene.renderer import RenderOptions, ViewRenderer, segment_radii
from stereo_mocap.core.scene.session import (
    REALISTIC_BASELINE_M,
    REALISTIC_BLEND_S,
    REALISTIC_FOCAL_PX,
    REALISTIC_HEIGHT,
    REALISTIC_HOLD_S,
    REALISTIC_RENDER,
    REALISTIC_WIDTH,
    CalibrationStart,
    RigPlacement,
    calibration_start_frames,
    describe_rig,
    fit_rig,
    place_travel,
    transform_clip,
    with_calibration_start,
)

DEFAULT_DURATION_S = 10.0
# A marker counts as visible when more than this share of its blob is seen.
VISIBLE_FRACTION = 0.5


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a synthetic scene; equal configs give identical frames.

    Attributes:
        motion: procedural motion name (see ``MOTIONS``); ignored when ``bvh_path`` is set.
        bvh_path: a BVH file to play back instead (CMU MB or 3dsMax naming).
        bvh_placement: how a BVH clip is put in front of the rig. ``'in_place'``: turned to
            face the rig in its first frame, its horizontal travel removed (a treadmill), so
            any clip stays 2.5-3.5 m away and starts in the pose automatic labelling expects.
            ``'across'``: its travel turned to run across the view, centred on the origin
            (a walk is then seen side-on). ``'travel'``: its real travel kept (turned so
            the first frame faces +x, shifted so it starts at the origin); the rig is then
            fitted to the whole clip (``rig_placement``).
        duration_s: the motion's length, s (the calibration start comes on top); None
            plays 10 s of a procedural motion or a whole BVH.
        fps: camera frame rate, frames per second.
        body_height_m: the person's height (procedural motions; a BVH brings its own).
        seed: seeds the motion's variations and the pixel noise.
        width, height: image size, pixels.
        focal_px: focal length of both (ideal, distortion-free) cameras, pixels.
        baseline_m: distance between the optical centres, metres.
        vergence_deg: 0 for the paper's parallel axes; > 0 turns the cameras towards
            each other by this much in total (a converged rig).
        distance_m: from the rig to the person's starting point, metres (fixed rig only).
        camera_height_m: optical centres' height above the floor, metres (fixed rig only).
        render: appearance: marker size, noise, blur, grey levels.
        calibration_hold_s: seconds of a static A-pose before the motion (arms 45 deg from
            the body, legs straight, standing where the motion starts and facing as its
            first frame); 0 for none (and then no blend either).
        calibration_blend_s: seconds of blending from the A-pose into the motion's first
            frame after the hold (slerped local rotations, lerped root position).
        rig_placement: ``'fixed'``: ``distance_m`` / ``camera_height_m`` on +x as above;
            ``'fit'``: one rig pose fitted to every joint of every frame
            (``session.fit_rig``: inside both images by ``rig_margin_px``, no joint nearer
            than ``rig_min_distance_m``). None: ``'fit'`` for ``bvh_placement='travel'``
            clips, ``'fixed'`` otherwise.
        rig_margin_px: least distance of any joint from the image border, pixels ('fit').
        rig_min_distance_m: least depth of any joint in front of the rig, metres ('fit').
    """

    motion: str = 'walk'
    bvh_path: str | None = None
    bvh_placement: str = 'in_place'
    duration_s: float | None = None
    fps: float = 30.0
    body_height_m: float = 1.75
    seed: int = 0
    width: int = 640
    height: int = 480
    focal_px: float = 500.0
    baseline_m: float = 0.3
    vergence_deg: float = 0.0
    distance_m: float = 3.0
    camera_height_m: float = 1.1
    render: RenderOptions = field(default_factory=RenderOptions)
    calibration_hold_s: float = 0.0
    calibration_blend_s: float = 0.5
    rig_placement: str | None = None
    rig_margin_px: float = 20.0
    rig_min_distance_m: float = 2.0

    @classmethod
    def realistic(cls, source: str | Path, duration_s: float | None = None,
                  **overrides) -> 'SceneConfig':
        """A user's session: real travel, one fitted rig, an A-pose start, realistic images.

        640 x 480 px, f = 600 px, B = 0.3 m, 2 cm markers, blur sigma 0.8 px, noise sigma 3
        grey levels (``session.REALISTIC_*``), a 1 s A-pose hold and a 0.5 s blend, the rig
        fitted to the whole clip (20 px margin, no joint nearer than 2 m).

        Args:
            source: a BVH file (a path ending in ``.bvh``, played with
                ``bvh_placement='travel'``) or a procedural motion name (see ``MOTIONS``).
            duration_s: the motion's length, s (None: the whole BVH, or 10 s).
            **overrides: any other ``SceneConfig`` field, e.g. ``seed`` or ``render``.

        Example:
            >>> config = SceneConfig.realistic('02_01_walk.bvh')  # doctest: +SKIP
        """
        fields = dict(width=REALISTIC_WIDTH, height=REALISTIC_HEIGHT,
                      focal_px=REALISTIC_FOCAL_PX, baseline_m=REALISTIC_BASELINE_M,
                      render=REALISTIC_RENDER, calibration_hold_s=REALISTIC_HOLD_S,
                      calibration_blend_s=REALISTIC_BLEND_S, rig_placement='fit',
                      duration_s=duration_s)
        if str(source).lower().endswith('.bvh'):
            fields.update(bvh_path=str(source), bvh_placement='travel')
        else:
            fields.update(motion=str(source))
        fields.update(overrides)
        return cls(**fields)


@dataclass(frozen=True)
class GroundTruth:
    """Exact ground truth of one stereo frame.

    Attributes:
        frame_index: 0-based frame number.
        stamp_s: capture time from the start of the scene, seconds.
        joints_world: (16, 3) joint centres, metres, world frame (z up).
        joints_left: (16, 3) joint centres, metres, left camera optical frame.
        pixels_left, pixels_right: (16, 2) projected joint centres, pixels.
        visible_fraction_left, visible_fraction_right: (16,) share of each marker's blob
            seen in that view (0 when hidden by the body or outside the image).
        visible_left, visible_right: (16,) bool, ``visible_fraction > 0.5``.
        root_position: (3,) pelvis position, metres, world frame.
        local_rotations: (16, 3, 3) entry 0 the pelvis orientation in the world frame,
            entry j joint j's rotation relative to its parent (identity in the T-pose).
    """

    frame_index: int
    stamp_s: float
    joints_world: np.ndarray
    joints_left: np.ndarray
    pixels_left: np.ndarray
    pixels_right: np.ndarray
    visible_fraction_left: np.ndarray
    visible_fraction_right: np.ndarray
    visible_left: np.ndarray
    visible_right: np.ndarray
    root_position: np.ndarray
    local_rotations: np.ndarray


@dataclass(frozen=True)
class StereoFrame:
    """One rendered stereo pair and its ground truth; images are (H, W) uint8 mono8."""

    left_image: np.ndarray
    right_image: np.ndarray
    truth: GroundTruth


def rig_pose_in_world(distance_m: float, camera_height_m: float, baseline_m: float,
                      vergence_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pose of the left camera's optical frame in the world frame.

    Returns:
        rotation: (3, 3) world-from-left-optical rotation (its columns are the optical
            x, y, z axes in world coordinates).
        position: (3,) the left optical centre in the world, metres.
    """
    # Looking along -x with z up: optical x (image right) is world +y, optical y is world -z.
    looking_back = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    # A converged rig: the left camera turns right by half the vergence (about optical y).
    rotation = looking_back @ axis_rotation('y', np.radians(vergence_deg) / 2.0)
    position = np.array([distance_m, -baseline_m / 2.0, camera_height_m])
    return rotation, position


BVH_PLACEMENTS = ('in_place', 'across', 'travel')
RIG_PLACEMENTS = ('fixed', 'fit')


def _initial_yaw_to_face_rig(clip: MotionClip) -> float:
    """Yaw (rad) that turns the clip's first frame to face +x (the rig), from the hip line."""
    first = clip.joint_positions[0]
    left = first[JOINT_INDEX['l_hip']] - first[JOINT_INDEX['r_hip']]
    forward = np.cross(left, [0.0, 0.0, 1.0])
    return -float(np.arctan2(forward[1], forward[0]))


def _place_bvh_clip(clip: MotionClip, placement: str) -> MotionClip:
    """Move a BVH clip into the scene (see ``SceneConfig.bvh_placement``)."""
    if placement == 'travel':
        return place_travel(clip)
    root_xy = clip.root_positions[:, :2]
    travel = root_xy[-1] - root_xy[0]
    if placement == 'across' and np.linalg.norm(travel) > 0.5:
        yaw = np.pi / 2.0 - np.arctan2(travel[1], travel[0])
    else:
        yaw = _initial_yaw_to_face_rig(clip)
    turn = axis_rotation('z', yaw)
    turned_xy = root_xy @ turn[:2, :2].T
    shift = np.zeros((clip.num_frames, 3))
    if placement == 'in_place':
        # Every frame moved by the same horizontal offset as its pelvis: a treadmill.
        shift[:, :2] = -turned_xy
    else:
        shift[:, :2] = -0.5 * (turned_xy.min(axis=0) + turned_xy.max(axis=0))
    return transform_clip(clip, yaw, shift)


def _bvh_clip(path: str, fps: float) -> MotionClip:
    """Play a whole BVH file back at the scene's frame rate (nearest BVH frame at or before t)."""
    from stereo_mocap.core.body.bvh import BvhMotion

    motion = BvhMotion.from_file(path)
    num_frames = max(1, int(np.floor(motion.duration_s * fps + 1e-9)))
    source = np.minimum(np.floor(np.arange(num_frames) / fps * motion.fps + 1e-9).astype(int),
                        motion.num_frames - 1)
    return MotionClip(motion.skeleton, fps, motion.root_positions[source],
                      motion.local_rotations[source], motion.joint_positions[source])


def _first_frames(clip: MotionClip, duration_s: float | None) -> MotionClip:
    """The clip's first ``duration_s`` seconds (at least one frame; None: all of it)."""
    if duration_s is None:
        return clip
    count = min(clip.num_frames, max(1, int(np.floor(duration_s * clip.fps + 1e-9))))
    return MotionClip(clip.skeleton, clip.fps, clip.root_positions[:count],
                      clip.local_rotations[:count], clip.joint_positions[:count])


class SyntheticStereoScene:
    """A deterministic stereo sequence of a moving person with exact ground truth.

    Example:
        >>> scene = SyntheticStereoScene(SceneConfig(motion='arm_wave', duration_s=1.0))
        >>> frame = scene.frame(0)
        >>> frame.left_image.shape, frame.truth.joints_world.shape
        ((480, 640), (16, 3))
    """

    def __init__(self, config: SceneConfig | None = None):
        self.config = config = config or SceneConfig()
        if not config.fps > 0:
            raise StereoMocapError(f'scene fps must be positive, got {config.fps}')
        if config.bvh_path is not None:
            if not Path(config.bvh_path).is_file():
                raise StereoMocapError(f'BVH file {config.bvh_path} does not exist')
            if config.bvh_placement not in BVH_PLACEMENTS:
                raise StereoMocapError(f'bvh_placement {config.bvh_placement!r} is not one of '
                                       f'{", ".join(BVH_PLACEMENTS)}')
            whole = _bvh_clip(config.bvh_path, config.fps)
            if config.bvh_placement == 'travel':
                # A session's rig is set up before it starts: fitted to the whole clip even
                # when duration_s plays only its beginning (same rig for any duration).
                whole = place_travel(whole)
                self.clip = _first_frames(whole, config.duration_s)
            else:
                # These placements depend on the played part's travel: place what is played.
                whole = self.clip = _place_bvh_clip(_first_frames(whole, config.duration_s),
                                                    config.bvh_placement)
        else:
            if config.motion not in MOTIONS:
                raise StereoMocapError(
                    f'unknown motion {config.motion!r}: choose one of '
                    f'{", ".join(sorted(MOTIONS))}, or set bvh_path')
            duration = DEFAULT_DURATION_S if config.duration_s is None else config.duration_s
            whole = self.clip = make_motion(
                config.motion, Skeleton.from_height(config.body_height_m), config.fps,
                duration, config.seed)
        #: Frames of the calibration A-pose hold and blend before the motion's first frame.
        self.calibration: CalibrationStart = calibration_start_frames(
            config.fps, config.calibration_hold_s, config.calibration_blend_s)
        played = self.clip
        self.clip = with_calibration_start(played, self.calibration)
        # Every joint the rig must keep in view (the whole clip, calibration start included).
        in_view = (self.clip if whole is played
                   else with_calibration_start(whole, self.calibration)).joint_positions
        self.skeleton = self.clip.skeleton
        self.rig = StereoRig.converged(config.width, config.height, config.focal_px,
                                       config.baseline_m, config.vergence_deg)
        rig_placement = config.rig_placement
        if rig_placement is None:
            travel = config.bvh_path is not None and config.bvh_placement == 'travel'
            rig_placement = 'fit' if travel else 'fixed'
        if rig_placement not in RIG_PLACEMENTS:
            raise StereoMocapError(f'rig_placement {config.rig_placement!r} is not one of '
                                   f'{", ".join(RIG_PLACEMENTS)} (or None)')
        if rig_placement == 'fit':
            placement = fit_rig(in_view, self.rig, config.rig_margin_px,
                                config.rig_min_distance_m)
        else:
            placement = describe_rig(*rig_pose_in_world(
                config.distance_m, config.camera_height_m, config.baseline_m,
                config.vergence_deg), self.rig, in_view)
        #: The rig's pose and the nearest / farthest joint depths over the whole clip.
        self.placement: RigPlacement = placement
        self.world_from_left = placement.world_from_left
        self.left_position = placement.left_position
        radii = segment_radii(self.skeleton, config.render.body_scale)
        self._views = (ViewRenderer(self.rig.left, radii, config.render),
                       ViewRenderer(self.rig.right, radii, config.render))

    @property
    def num_frames(self) -> int:
        """Number of stereo frames in the scene."""
        return self.clip.num_frames

    def __len__(self) -> int:
        return self.num_frames

    @property
    def fps(self) -> float:
        """Frame rate, frames per second."""
        return self.config.fps

    def world_to_left(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points (m) to the left camera's optical frame (m)."""
        return (np.asarray(points_world) - self.left_position) @ self.world_from_left

    def frame(self, index: int) -> StereoFrame:
        """Render stereo frame ``index`` (0-based) with its ground truth."""
        if not 0 <= index < self.num_frames:
            raise IndexError(f'frame {index} is outside 0..{self.num_frames - 1}')
        joints_world = self.clip.joint_positions[index]
        joints_left = self.world_to_left(joints_world)
        joints_right = self.rig.left_to_right(joints_left)
        # One noise stream per frame and view, so any frame renders the same on its own.
        rng_left, rng_right = (np.random.default_rng([self.config.seed, index, view])
                               for view in (0, 1))
        left = self._views[0].render(joints_left, rng_left)
        right = self._views[1].render(joints_right, rng_right)
        truth = GroundTruth(
            frame_index=index,
            stamp_s=index / self.config.fps,
            joints_world=joints_world.copy(),
            joints_left=joints_left,
            pixels_left=left.pixels,
            pixels_right=right.pixels,
            visible_fraction_left=left.visible_fraction,
            visible_fraction_right=right.visible_fraction,
            visible_left=left.visible_fraction > VISIBLE_FRACTION,
            visible_right=right.visible_fraction > VISIBLE_FRACTION,
            root_position=self.clip.root_positions[index].copy(),
            local_rotations=self.clip.local_rotations[index].copy(),
        )
        return StereoFrame(left.image, right.image, truth)

    def __iter__(self) -> Iterator[StereoFrame]:
        for index in range(self.num_frames):
            yield self.frame(index)
