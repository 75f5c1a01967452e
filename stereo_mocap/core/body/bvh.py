"""BVH motion capture files: a parser, forward kinematics, and playback on our 16-joint skeleton.

Two layers:

* ``read_bvh(path) -> BvhClip`` parses an ASCII BVH file (HIERARCHY + MOTION) as it is: joint
  tree, offsets and channel values in the file's own units and axes. ``BvhClip.forward_kinematics``
  evaluates it, vectorised over frames, still in file units and file axes.
* ``BvhMotion.from_file(path)`` plays a clip on our 16-joint ``Skeleton``: it maps 16 of the BVH
  joints onto ``JOINT_NAMES``, converts to metres and to our z-up frame, drops the synthetic
  T-pose first frame of the "MB-friendly" CMU releases, and fits our model's local rotations.

BVH conventions used here (the usual reading of the format, which the files do not state):
a joint's local transform is ``T(offset + position channels) @ R``, where R composes the
rotation channels in the listed order about moving axes, angles in degrees
(``Zrotation Yrotation Xrotation`` gives ``Rz @ Ry @ Rx``); the global transform is the parent's
global transform times the local one. Position channels translate in the parent's frame whatever
their place in the channel list.

Axes and units. CMU BVH files are Y up, with the character facing +Z and its left along +X; our
world/body frame is x forward, y left, z up (REP 103). So ``world = (z_bvh, x_bvh, y_bvh)``:
``p_world = C @ p_bvh`` with the cyclic permutation ``C = BVH_Y_UP_TO_Z_UP`` (a proper rotation,
det +1), and rotations become ``C @ R_bvh @ C.T``. Lengths are multiplied by ``unit_m``
(``CMU_UNIT_M`` for CMU files). World z = 0 is the BVH's y = 0, the capture floor in CMU files
(with a foot down, its ankle joint is 3-10 cm above it).

Rest pose. ``BvhMotion.skeleton`` follows our convention (``skeleton.py``): its rest pose is our
T-pose, and an identity local rotation means that T-pose, not the BVH's zero-rotation pose (in
CMU files the latter has the legs splayed about 20 degrees outwards, and in the 3dsMax-friendly
release 131_01 the arms hang straight down). Bone lengths are the BVH's, measured between the
mapped joints in its zero-rotation pose; directions are canonical:

* limbs: shoulder -> elbow -> wrist straight along +y (left) / -y (right), hip -> knee -> ankle
  straight down (-z);
* torso: pelvis -> chest, chest -> neck and neck -> head straight up (+z); the two hips level
  and square about the pelvis, and the two shoulders about the chest: both joints of a pair at
  the mean forward and vertical offset of the BVH's two (so the hips keep the CMU forward
  offset of 3.5-8.5 cm from the Hips joint), each at its own BVH length. The line between them
  is exactly along y; the pair is mirror-symmetric up to the BVH's own left/right length
  difference (the lateral offsets differ by up to 3.6 mm for the hips and 16 mm for the
  shoulders, 131_01). Every rigid segment thus keeps the BVH's length exactly.

The torso is made canonical too because it does not hurt the position fit: our two rigid torso
bodies cannot follow the BVH's bending spine exactly anyway (see below), and the canonical
shapes are as good a rigid template as the BVH's zero pose, or better. Measured on the four
shared clips (01_01 / 02_01 / 131_01 / run), the whole-body mean FK error is 2.49 / 0.95 /
1.54 / 1.75 cm against 3.22 / 1.48 / 1.57 / 1.79 cm with the BVH's rest torso (the earlier
geometry; straightening the limbs alone moves no joint), and the worst joint error is 8.2 /
2.7 / 10.3 / 4.4 cm against 9.6 / 3.5 / 10.6 / 4.4 cm. It also makes identity pelvis and chest
rotations mean an upright, square torso, as for ``Skeleton.from_height``, so joint angles
measured against either skeleton mean the same thing. The pelvis height puts the lower ankle
of the T-pose on z = 0.

Rotations. Each of our joints j has a constant correction ``Q_j``, computed once from the two
rest poses: the rotation taking the rest directions of j's children in our skeleton onto their
directions in the BVH's zero-rotation pose (the minimal rotation for one child, the best-fit
rotation for the three children of the pelvis or of the chest). With ``G_j`` the mapped BVH
joint's global frame, ``G_j @ Q_j`` is the BVH's frame re-based on our rest pose: it maps our
rest child direction onto the current BVH segment, with the BVH's twist about it. The fitted
global rotation of joint j is the best-fit (Wahba) rotation taking our rest child directions
onto the current child directions (weight 1 each), plus the axes of ``G_j @ Q_j`` (weight 0.1),
which fix the twist of single-child joints. Along the limbs and for the neck, where our segment
is one BVH segment driven by the mapped joint's rotation, both terms agree and the fitted global
rotation is exactly ``G_j @ Q_j``. A leaf (head, wrists, ankles) has no child of ours: it takes
its parent's correction, global ``G_j @ Q_parent``, so its local rotation is the BVH's own local
rotation of that joint relative to the mapped parent, conjugated into our parent's frame
(``Q_p.T @ G_p.T @ G_j @ Q_p``): the identity when the hand (foot, head) sits on the forearm
(shin, neck) as in the BVH's zero pose, and following the BVH's wrist (ankle, head) motion.

Ground truth. ``BvhMotion.joint_positions`` are the BVH's own forward-kinematics positions of the
mapped joints (converted): they are primary, and are what an evaluation should compare against.
``BvhMotion.local_rotations`` are *fitted* (above). Running our ``Skeleton.forward_kinematics``
on them reproduces the BVH's segment vectors exactly (to rounding) along the one-to-one limb
chains (shoulder-elbow-wrist, hip-knee-ankle) and neck-head. Joint positions are only
approximate across the connector joints, because our torso is two rigid bodies where CMU's is a
longer chain of rotating joints.
Our pelvis carries both hips and the chest, but in CMU files two rotating spine joints
(LowerBack and Spine, or lowerback and Chest) lie between Hips and the chest joint, so the
pelvis-chest vector changes length and direction as the back bends. Our chest carries the neck
and both shoulders, but the CMU neck hangs from a rotating connector (Neck in MB files, lowerneck
in 3dsMax files), so the chest-neck-shoulder triangle changes shape. (The clavicle and hip
connectors, LeftShoulder/LeftCollar and LHipJoint, have rotation channels too, and would add to
this, but they are zero in every frame of the shared CMU clips.) The fitted pelvis and chest are
the best rigid compromise, and their error is inherited by everything below them in our tree:
the arms hang from a slightly misplaced shoulder, the legs from a slightly misplaced hip, while
the segment vectors along each limb chain stay exact. Measured ``|FK - joint_positions|``, cm,
max / mean over all frames (the head has the neck's error, the elbow and wrist their shoulder's,
the knee and ankle their hip's; the last row is over all 16 joints, the pelvis being exact):

==========  =============  =============  =============  =============
joint       01_01          02_01          131_01         run
==========  =============  =============  =============  =============
chest       7.69 / 3.64    2.40 / 1.31    10.06 / 2.23   3.32 / 1.72
neck        7.26 / 3.39    2.22 / 1.08    9.80 / 2.30    3.59 / 1.41
r_shoulder  8.15 / 3.81    2.65 / 1.55    10.26 / 2.35   4.17 / 2.83
l_shoulder  8.17 / 3.84    2.66 / 1.57    10.32 / 2.37   4.39 / 3.04
r_hip       2.42 / 1.15    0.87 / 0.40    3.00 / 0.63    2.28 / 0.96
l_hip       2.19 / 0.99    0.65 / 0.37    2.70 / 0.62    2.42 / 0.99
all joints  8.17 / 2.49    2.66 / 0.95    10.32 / 1.54   4.39 / 1.75
==========  =============  =============  =============  =============
"""

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo_mocap.core.body.rotations import best_fit_rotation, euler_to_matrix
from stereo_mocap.core.body.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    PARENTS,
    Skeleton,
)
from stereo_mocap.core.errors import BvhError

# Metres per CMU length unit. Checked in shared/data/real/SOURCES.md section 2: the bvh11
# repository's metre-scaled copies of the CMU clips differ from the originals by this factor on
# every offset, and it puts the CMU hip height at stance (16-17 units) at about 0.9 m.
CMU_UNIT_M = 0.056444

POSITION_CHANNELS: tuple[str, ...] = ('Xposition', 'Yposition', 'Zposition')
ROTATION_CHANNELS: tuple[str, ...] = ('Xrotation', 'Yrotation', 'Zrotation')
_CHANNEL_BY_LOWER = {name.lower(): name for name in POSITION_CHANNELS + ROTATION_CHANNELS}

# p_world = C @ p_bvh for a Y-up BVH whose character faces +Z with its left along +X:
# world x (forward) = bvh z, world y (left) = bvh x, world z (up) = bvh y.
BVH_Y_UP_TO_Z_UP = np.array([[0.0, 0.0, 1.0],
                             [1.0, 0.0, 0.0],
                             [0.0, 1.0, 0.0]])
BVH_Y_UP_TO_Z_UP.setflags(write=False)

# Our joint name -> BVH joint name, for the two CMU conversions in circulation. The chest is the
# joint where the neck and both clavicles branch off (Spine1 / Chest2). The neck is the joint
# one segment above it: in MB files Neck sits exactly at Spine1 (zero offset, a connector) and
# would make a zero-length chest-neck segment, so we take Neck1; in 3dsMax files the connector
# is called lowerneck and the next joint Neck. Shoulder/elbow/wrist are the arm joints proper,
# not the clavicles (MB LeftShoulder / 3dsMax LeftCollar, both zero-offset connectors).
CMU_MB_JOINT_MAP: dict[str, str] = {
    'pelvis': 'Hips',
    'chest': 'Spine1', 'neck': 'Neck1', 'head': 'Head',
    'r_shoulder': 'RightArm', 'r_elbow': 'RightForeArm', 'r_wrist': 'RightHand',
    'l_shoulder': 'LeftArm', 'l_elbow': 'LeftForeArm', 'l_wrist': 'LeftHand',
    'r_hip': 'RightUpLeg', 'r_knee': 'RightLeg', 'r_ankle': 'RightFoot',
    'l_hip': 'LeftUpLeg', 'l_knee': 'LeftLeg', 'l_ankle': 'LeftFoot',
}
CMU_3DSMAX_JOINT_MAP: dict[str, str] = {
    'pelvis': 'Hips',
    'chest': 'Chest2', 'neck': 'Neck', 'head': 'Head',
    'r_shoulder': 'RightShoulder', 'r_elbow': 'RightElbow', 'r_wrist': 'RightWrist',
    'l_shoulder': 'LeftShoulder', 'l_elbow': 'LeftElbow', 'l_wrist': 'LeftWrist',
    'r_hip': 'RightHip', 'r_knee': 'RightKnee', 'r_ankle': 'RightAnkle',
    'l_hip': 'LeftHip', 'l_knee': 'LeftKnee', 'l_ankle': 'LeftAnkle',
}
BUILTIN_JOINT_MAPS: dict[str, dict[str, str]] = {
    'CMU MB-friendly': CMU_MB_JOINT_MAP,
    'CMU 3dsMax-friendly': CMU_3DSMAX_JOINT_MAP,
}

# T-pose first-frame detection: 18 m/s (0.15 m in one 1/120 s frame) is beyond any joint in
# walking, running or jumping; the fastest real frame-to-frame step in the shared CMU clips is
# 0.12 m (a foot in the run excerpt), while the synthetic T-pose frame of the MB-friendly
# releases jumps a joint by 0.63-0.92 m. Throwing or striking clips may need an explicit choice.
_MAX_JOINT_SPEED_M_S = 18.0
# Never call a jump below this "impossible", whatever the frame rate (high-rate files).
_MIN_IMPOSSIBLE_JUMP_M = 0.15

# Weight of the reference frame axes (the mapped BVH joint's frame re-based on our rest pose,
# ``G_j @ Q_j``) in the rotation fit, against 1 per child direction: small, so the child
# directions (the positions) dominate, but non-zero so the twist of single-child joints is
# defined and follows the BVH.
_FRAME_AXES_WEIGHT = 0.1

_TOKEN = re.compile(r'[{}]|[^\s{}]+')


def _fail(source: str, line: int, message: str) -> BvhError:
    return BvhError(f'{source}, line {line}: {message}')


@dataclass(frozen=True, eq=False)
class BvhClip:
    """A parsed BVH file, in the file's own units and axes.

    Attributes:
        source: where the clip came from (file path), used in error messages.
        joint_names: (J,) names of the ROOT and JOINT entries in file order (End Sites excluded).
        parents: (J,) index of each joint's parent, -1 for the root; parents precede children.
        offsets: (J, 3) float64, file units, each joint's OFFSET in its parent's frame.
        channels: (J,) per joint, the tuple of its channel names in file order, e.g.
            ``('Xposition', 'Yposition', 'Zposition', 'Zrotation', 'Yrotation', 'Xrotation')``.
        motion: (F, C) float64, one row per frame; columns follow ``channels`` joint by joint.
            Positions in file units, rotations in degrees.
        frame_time_s: seconds per frame (``Frame Time``).
        end_sites: ((parent index, (3,) offset in file units), ...) for each End Site.
    """

    source: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    motion: np.ndarray
    frame_time_s: float
    end_sites: tuple[tuple[int, np.ndarray], ...] = ()

    def __post_init__(self):
        num_joints = len(self.joint_names)
        offsets = np.array(self.offsets, dtype=np.float64)
        motion = np.array(self.motion, dtype=np.float64)
        num_channels = sum(len(c) for c in self.channels)
        if (len(self.parents) != num_joints or len(self.channels) != num_joints
                or offsets.shape != (num_joints, 3)):
            raise BvhError(f'{self.source}: joint_names, parents, channels and offsets (J, 3) '
                           f'must describe the same {num_joints} joints')
        if any(not -1 <= p < j or (p == -1) != (j == 0) for j, p in enumerate(self.parents)):
            raise BvhError(f'{self.source}: parents must be -1 for joint 0 only and precede '
                           f'their children, got {self.parents}')
        for name, channels in zip(self.joint_names, self.channels, strict=True):
            unknown = [c for c in channels if c not in _CHANNEL_BY_LOWER.values()]
            if unknown or len(set(channels)) != len(channels):
                raise BvhError(f'{self.source}: joint {name} has bad channels {channels}')
        if motion.ndim != 2 or motion.shape[1] != num_channels:
            raise BvhError(f'{self.source}: motion must be (frames, {num_channels}), '
                           f'got {motion.shape}')
        if not (math.isfinite(self.frame_time_s) and self.frame_time_s > 0.0):
            raise BvhError(f'{self.source}: frame time must be positive, got {self.frame_time_s}')
        for array in (offsets, motion):
            array.setflags(write=False)
        object.__setattr__(self, 'offsets', offsets)
        object.__setattr__(self, 'motion', motion)

    @property
    def num_frames(self) -> int:
        """Number of frames F."""
        return self.motion.shape[0]

    @property
    def fps(self) -> float:
        """Frames per second, ``1 / frame_time_s``."""
        return 1.0 / self.frame_time_s

    def joint_index(self, name: str) -> int:
        """Index of the named joint in ``joint_names``; BvhError if there is none."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise BvhError(f'{self.source}: no joint named {name!r}; joints are '
                           f'{", ".join(self.joint_names)}') from None

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in file units and axes with every channel at zero."""
        positions, _ = self._evaluate(np.zeros((1, self.motion.shape[1])))
        return positions[0]

    def forward_kinematics(self, frames=None) -> tuple[np.ndarray, np.ndarray]:
        """Global joint positions and orientations, in file units and file axes.

        Args:
            frames: None for all frames, or anything that indexes the frame axis of ``motion``
                (an int, a slice, an index array).

        Returns:
            positions: (F, J, 3) file units, each joint's origin in the file's world frame.
            global_rotations: (F, J, 3, 3) each joint's frame in the file's world frame
                (``v_world = R @ v_joint``).
        """
        motion = self.motion if frames is None else self.motion[frames]
        return self._evaluate(np.atleast_2d(motion))

    def _evaluate(self, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        num_frames, num_joints = motion.shape[0], len(self.joint_names)
        positions = np.empty((num_frames, num_joints, 3))
        rotations = np.empty((num_frames, num_joints, 3, 3))
        column = 0
        for joint, (parent, channels) in enumerate(zip(self.parents, self.channels,
                                                       strict=True)):
            values = motion[:, column:column + len(channels)]
            column += len(channels)
            translation = np.repeat(self.offsets[joint][None, :], num_frames, axis=0)
            order, rotation_columns = '', []
            for k, name in enumerate(channels):
                axis = name[0].lower()
                if name in POSITION_CHANNELS:
                    translation[:, 'xyz'.index(axis)] += values[:, k]
                else:
                    order += axis
                    rotation_columns.append(k)
            local = euler_to_matrix(np.radians(values[:, rotation_columns]), order)
            if parent < 0:
                positions[:, joint] = translation
                rotations[:, joint] = local
            else:
                positions[:, joint] = positions[:, parent] + np.einsum(
                    'fij,fj->fi', rotations[:, parent], translation)
                rotations[:, joint] = rotations[:, parent] @ local
        return positions, rotations


class _Tokens:
    """The HIERARCHY part of a BVH file as a stream of (token, line number), read lazily."""

    def __init__(self, lines: list[str], source: str):
        self.lines = lines
        self.source = source
        self._next_line = 0         # index of the next line to tokenise
        self._tokens: list[str] = []
        self._k = 0

    @property
    def line(self) -> int:
        """1-based number of the line holding the next token (or the last line read, at EOF)."""
        self._fill()
        return max(self._next_line, 1)

    @property
    def rest_start(self) -> int:
        """Index of the first line not yet tokenised; the current line must be used up."""
        return self._next_line

    def line_used_up(self) -> bool:
        """Whether every token of the current line has been taken."""
        return self._k >= len(self._tokens)

    def _fill(self) -> bool:
        while self._k >= len(self._tokens):
            if self._next_line >= len(self.lines):
                return False
            self._tokens = _TOKEN.findall(self.lines[self._next_line])
            self._next_line += 1
            self._k = 0
        return True

    def peek(self) -> str | None:
        """The next token without taking it, None at end of file."""
        return self._tokens[self._k] if self._fill() else None

    def take(self, expected: str) -> str:
        """Take the next token; ``expected`` describes it for the end-of-file error."""
        if not self._fill():
            raise _fail(self.source, self.line,
                        f'unexpected end of file: expected {expected}')
        token = self._tokens[self._k]
        self._k += 1
        return token

    def take_keyword(self, keyword: str, context: str = '') -> None:
        """Take the next token and check it is ``keyword`` (case-insensitive)."""
        line = self.line
        token = self.take(f'{keyword!r}{context}')
        if token.lower() != keyword.lower():
            raise _fail(self.source, line, f'expected {keyword!r}{context}, found {token!r}')

    def take_number(self, what: str) -> float:
        """Take the next token as a finite float."""
        line = self.line
        token = self.take(what)
        try:
            value = float(token)
        except ValueError:
            raise _fail(self.source, line, f'expected {what}, found {token!r}') from None
        if not math.isfinite(value):
            raise _fail(self.source, line, f'expected {what}, found {token!r}')
        return value

    def take_rest_of_line(self) -> list[str]:
        """Take the remaining tokens of the current line, stopping before a '{'."""
        taken = []
        while self._k < len(self._tokens) and self._tokens[self._k] != '{':
            taken.append(self._tokens[self._k])
            self._k += 1
        return taken


class _HierarchyBuilder:
    def __init__(self, tokens: _Tokens):
        self.tokens = tokens
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[tuple[float, float, float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: list[tuple[int, np.ndarray]] = []

    def joint(self, keyword: str, parent: int, line: int) -> None:
        """Parse ``<keyword> name { OFFSET .. CHANNELS .. children }``.

        The keyword (ROOT or JOINT) has been taken from ``line``; the name follows on that line.
        """
        tokens, source = self.tokens, self.tokens.source
        name_tokens = tokens.take_rest_of_line()
        if not name_tokens:
            raise _fail(source, line, f'expected a joint name after {keyword}')
        name = ' '.join(name_tokens)
        if name in self.names:
            raise _fail(source, line, f'joint name {name!r} is used twice')
        index = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append((0.0, 0.0, 0.0))
        self.channels.append(())
        context = f' after {keyword} {name}'
        tokens.take_keyword('{', context)
        seen_offset = False
        while True:
            line = tokens.line
            token = tokens.take(f"'}}' closing {keyword} {name} (unbalanced braces?)")
            word = token.lower()
            if word == 'offset':
                self.offsets[index] = self._offset(f'{keyword} {name}')
                seen_offset = True
            elif word == 'channels':
                self.channels[index] = self._channels(name)
            elif word == 'joint':
                self.joint('JOINT', index, line)
            elif word == 'end':
                tokens.take_keyword('Site', ' after End')
                self._end_site(index)
            elif token == '}':
                break
            elif word == 'motion':
                raise _fail(source, line, f"found MOTION before the '}}' closing {keyword} "
                                          f'{name} (unbalanced braces?)')
            else:
                raise _fail(source, line, f'expected OFFSET, CHANNELS, JOINT, End Site or '
                                          f"'}}' in {keyword} {name}, found {token!r}")
        if not seen_offset:
            raise _fail(source, line, f'expected an OFFSET in {keyword} {name}')

    def _offset(self, owner: str) -> tuple[float, float, float]:
        return tuple(self.tokens.take_number(f'OFFSET {axis} of {owner} (a number)')
                     for axis in 'xyz')

    def _channels(self, name: str) -> tuple[str, ...]:
        tokens, source = self.tokens, self.tokens.source
        line = tokens.line
        count_token = tokens.take(f'the channel count of {name}')
        if not count_token.isdigit() or int(count_token) > 6:
            raise _fail(source, line, f'expected a channel count 0-6 for {name}, '
                                      f'found {count_token!r}')
        channels = []
        for _ in range(int(count_token)):
            line = tokens.line
            token = tokens.take(f'a channel name of {name}')
            if token.lower() not in _CHANNEL_BY_LOWER:
                raise _fail(source, line, f'expected a channel name (Xposition .. Zrotation) '
                                          f'for {name}, found {token!r}')
            channels.append(_CHANNEL_BY_LOWER[token.lower()])
        if len(set(channels)) != len(channels):
            raise _fail(source, line, f'joint {name} lists a channel twice: {channels}')
        return tuple(channels)

    def _end_site(self, parent: int) -> None:
        tokens = self.tokens
        owner = f'the End Site of {self.names[parent]}'
        tokens.take_keyword('{', f' opening {owner}')
        tokens.take_keyword('OFFSET', f' in {owner}')
        offset = np.array(self._offset(owner))
        offset.setflags(write=False)
        self.end_sites.append((parent, offset))
        tokens.take_keyword('}', f' closing {owner} (unbalanced braces?)')


def _parse_motion(lines: list[str], start: int, header_line: int, source: str,
                  num_channels: int, tokens: _Tokens) -> tuple[np.ndarray, float]:
    """Parse ``Frames: N``, ``Frame Time: dt`` and the frame rows; returns (motion, dt)."""
    line = tokens.line
    token = tokens.take("'Frames:' after MOTION")
    if token.lower() == 'frames':
        tokens.take_keyword(':', ' after Frames')
    elif token.lower() != 'frames:':
        raise _fail(source, line, f"expected 'Frames:' after MOTION, found {token!r}")
    line = tokens.line
    count = tokens.take_number('the number of frames')
    if count < 0 or count != int(count):
        raise _fail(source, line, f'expected a whole number of frames, found {count}')
    tokens.take_keyword('Frame', ' (the Frame Time line)')
    line = tokens.line
    token = tokens.take("'Time:'")
    if token.lower() == 'time':
        tokens.take_keyword(':', ' after Frame Time')
    elif token.lower() != 'time:':
        raise _fail(source, line, f"expected 'Frame Time:', found 'Frame {token}'")
    line = tokens.line
    frame_time = tokens.take_number('the frame time in seconds')
    if frame_time <= 0.0:
        raise _fail(source, line, f'expected a positive frame time, found {frame_time}')
    if not tokens.line_used_up():
        raise _fail(source, line, f'expected the end of the Frame Time line, found '
                                  f'{tokens.take("")!r}')
    rows, row_lines = [], []
    for index in range(tokens.rest_start, len(lines)):
        values = lines[index].split()
        if not values:
            continue
        if len(values) != num_channels:
            raise _fail(source, index + 1,
                        f'expected {num_channels} channel values in frame {len(rows) + 1} '
                        f'(the HIERARCHY declares {num_channels} channels), found {len(values)}')
        rows.append(values)
        row_lines.append(index + 1)
    if len(rows) != int(count):
        where = row_lines[-1] if row_lines else header_line
        raise _fail(source, where, f'expected {int(count)} frame rows (the Frames line), '
                                   f'found {len(rows)}')
    try:
        motion = np.array(rows, dtype=np.float64).reshape(len(rows), num_channels)
    except ValueError:
        motion = None
    if motion is None or not np.all(np.isfinite(motion)):
        for values, row_line in zip(rows, row_lines, strict=True):
            for column, value in enumerate(values):
                try:
                    ok = math.isfinite(float(value))
                except ValueError:
                    ok = False
                if not ok:
                    raise _fail(source, row_line, f'expected a number for channel '
                                                  f'{column + 1}, found {value!r}')
    return motion, frame_time


def parse_bvh(text: str, source: str = '<string>') -> BvhClip:
    """Parse the text of an ASCII BVH file.

    Args:
        text: the whole file; LF, CRLF and CR line ends may be mixed, tabs and spaces both
            separate tokens.
        source: a name for the text (a path), used in error messages.

    Returns:
        The clip, in the file's units and axes.

    Raises:
        BvhError: naming ``source``, the line number and what was expected, if the text is
            not a well-formed BVH file.
    """
    lines = text.splitlines()
    tokens = _Tokens(lines, source)
    tokens.take_keyword('HIERARCHY', ' at the start of the file')
    builder = _HierarchyBuilder(tokens)
    line = tokens.line
    tokens.take_keyword('ROOT', ' after HIERARCHY')
    builder.joint('ROOT', -1, line)
    line = tokens.line
    token = tokens.peek()
    if token is None:
        raise _fail(source, line, 'unexpected end of file: expected the MOTION section')
    if token.lower() != 'motion':
        raise _fail(source, line, f"expected MOTION after the ROOT joint's closing '}}', "
                                  f'found {token!r} (unbalanced braces or a second ROOT?)')
    tokens.take('MOTION')
    num_channels = sum(len(c) for c in builder.channels)
    motion, frame_time = _parse_motion(lines, tokens.rest_start, line, source, num_channels,
                                       tokens)
    return BvhClip(source=source, joint_names=tuple(builder.names),
                   parents=tuple(builder.parents), offsets=np.array(builder.offsets),
                   channels=tuple(builder.channels), motion=motion, frame_time_s=frame_time,
                   end_sites=tuple(builder.end_sites))


def read_bvh(path) -> BvhClip:
    """Read an ASCII BVH file.

    Args:
        path: str or Path of the file.

    Returns:
        The clip, in the file's units and axes (see ``BvhClip``).

    Raises:
        BvhError: if the file cannot be read or is malformed; the message names the file, the
            line number and what was expected.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8', errors='replace')
    except OSError as error:
        raise BvhError(f'cannot read BVH file {path}: {error}') from None
    return parse_bvh(text, source=str(path))


def _resolve_joint_map(clip: BvhClip, joint_map: dict[str, str] | None) -> tuple[str, ...]:
    """The BVH joint name for each of JOINT_NAMES, from the built-in maps and ``joint_map``."""
    available = set(clip.joint_names)
    unknown = sorted(set(joint_map or {}) - set(JOINT_NAMES))
    if unknown:
        raise BvhError(f'{clip.source}: joint_map keys {unknown} are not our joint names; '
                       f'use {", ".join(JOINT_NAMES)}')
    # The built-in map with the most names present is the base; the user's entries override.
    convention, base = max(BUILTIN_JOINT_MAPS.items(),
                           key=lambda item: sum(n in available for n in item[1].values()))
    resolved = {ours: theirs for ours, theirs in base.items() if theirs in available}
    resolved.update(joint_map or {})
    missing = [ours for ours in JOINT_NAMES
               if ours not in resolved or resolved[ours] not in available]
    if missing:
        wrong = {ours: resolved[ours] for ours in missing if ours in resolved}
        found = {ours: resolved[ours] for ours in JOINT_NAMES if ours not in missing}
        raise BvhError(
            f'{clip.source}: cannot map our joints {missing} onto this BVH skeleton'
            + (f' (joint_map names {wrong} are not in the file)' if wrong else '')
            + f'. BVH joints available: {", ".join(clip.joint_names)}. Mapped so far '
            f'(closest built-in map: {convention}): {found}. Supply the missing ones as '
            f"BvhMotion.from_file(path, joint_map={{'l_wrist': 'LeftHand', ...}}) "
            f'(our name -> BVH joint name).')
    names = tuple(resolved[ours] for ours in JOINT_NAMES)
    indices = [clip.joint_index(name) for name in names]
    # Our tree must be embedded in theirs: each mapped joint a descendant of the mapped parent.
    for joint, parent in enumerate(PARENTS):
        if parent < 0:
            continue
        ancestor = clip.parents[indices[joint]]
        while ancestor >= 0 and ancestor != indices[parent]:
            ancestor = clip.parents[ancestor]
        if ancestor != indices[parent]:
            raise BvhError(
                f'{clip.source}: mapped joint {JOINT_NAMES[joint]} -> {names[joint]} is not '
                f'below {JOINT_NAMES[parent]} -> {names[parent]} in the BVH tree; fix it '
                f'with joint_map={{{JOINT_NAMES[joint]!r}: ...}}')
    return names


@dataclass(frozen=True, eq=False)
class BvhMotion:
    """A BVH clip played on our 16-joint skeleton: metres, our z-up world frame.

    Build with ``BvhMotion.from_file`` or ``BvhMotion.from_clip``. See the module docstring for
    which quantities are ground truth (``joint_positions``) and which are fitted
    (``local_rotations``).

    Attributes:
        skeleton: our ``Skeleton`` in our canonical T-pose with the BVH's bone lengths (the
            distances between the mapped joints in the BVH's zero-rotation pose, metres): arms
            along +-y, legs along -z, torso upright with level, square hips and shoulders (see
            the module docstring);
            pelvis height such that the lower ankle of the T-pose is at z = 0.
        joint_positions: (F, 16, 3) metres, world frame (x forward, y left, z up at the BVH's
            start), the BVH's own FK positions of the mapped joints, in JOINT_NAMES order.
        local_rotations: (F, 16, 3, 3) fitted local rotations of our model, relative to our
            T-pose: entry 0 the pelvis orientation in the world frame, entry j its rotation
            relative to its parent.
        frame_time_s: seconds per frame.
        bvh_joint_names: (16,) the BVH joint mapped to each of JOINT_NAMES.
        skipped_first_frame: whether the file's frame 0 (a synthetic T-pose) was dropped.
        source: the BVH file the motion came from.
    """

    skeleton: Skeleton
    joint_positions: np.ndarray
    local_rotations: np.ndarray
    frame_time_s: float
    bvh_joint_names: tuple[str, ...]
    skipped_first_frame: bool
    source: str = '<clip>'

    def __post_init__(self):
        positions = np.array(self.joint_positions, dtype=np.float64)
        rotations = np.array(self.local_rotations, dtype=np.float64)
        frames = positions.shape[0] if positions.ndim == 3 else -1
        if (positions.shape != (frames, NUM_JOINTS, 3) or frames < 1
                or rotations.shape != (frames, NUM_JOINTS, 3, 3)):
            raise BvhError(f'{self.source}: need joint_positions (F, {NUM_JOINTS}, 3) and '
                           f'local_rotations (F, {NUM_JOINTS}, 3, 3) with F >= 1, got '
                           f'{positions.shape} and {rotations.shape}')
        if not (math.isfinite(self.frame_time_s) and self.frame_time_s > 0.0):
            raise BvhError(f'{self.source}: frame time must be positive, got {self.frame_time_s}')
        for array in (positions, rotations):
            array.setflags(write=False)
        object.__setattr__(self, 'joint_positions', positions)
        object.__setattr__(self, 'local_rotations', rotations)

    @classmethod
    def from_file(cls, path, joint_map: dict[str, str] | None = None,
                  unit_m: float = CMU_UNIT_M,
                  skip_first_frame: bool | None = None) -> 'BvhMotion':
        """Read a BVH file and play it on our skeleton.

        Args:
            path: str or Path of an ASCII BVH file.
            joint_map: our joint name -> BVH joint name, overriding or completing the
                built-in CMU maps (the built-in map with the most of its names in the file is
                used for the joints not given). None: built-in maps only.
            unit_m: metres per file length unit (``CMU_UNIT_M`` for CMU files; 0.01 for
                centimetre files, 1.0 for metre files).
            skip_first_frame: None to drop frame 0 only if it is a synthetic pose (some mapped
                joint jumps impossibly far, by more than 18 m/s times the frame time and at
                least 0.15 m, between frames 0 and 1); True or False to force it.

        Returns:
            The motion, in metres and our z-up world frame.

        Raises:
            BvhError: if the file is malformed, or our joints cannot all be mapped (the
                message lists the missing joints, the available BVH joints and how to pass
                ``joint_map``).
        """
        return cls.from_clip(read_bvh(path), joint_map=joint_map, unit_m=unit_m,
                             skip_first_frame=skip_first_frame)

    @classmethod
    def from_clip(cls, clip: BvhClip, joint_map: dict[str, str] | None = None,
                  unit_m: float = CMU_UNIT_M,
                  skip_first_frame: bool | None = None) -> 'BvhMotion':
        """Play a parsed clip on our skeleton; arguments as for ``from_file``."""
        if not (math.isfinite(unit_m) and unit_m > 0.0):
            raise BvhError(f'{clip.source}: unit_m must be positive metres per file unit, '
                           f'got {unit_m!r}')
        names = _resolve_joint_map(clip, joint_map)
        indices = np.array([clip.joint_index(name) for name in names])
        c = BVH_Y_UP_TO_Z_UP
        positions_bvh, rotations_bvh = clip.forward_kinematics()
        positions = unit_m * np.einsum('ij,fkj->fki', c, positions_bvh[:, indices])
        frames_axes = c @ rotations_bvh[:, indices] @ c.T

        if skip_first_frame is None:
            skip = clip.num_frames >= 2 and bool(
                np.max(np.linalg.norm(positions[1] - positions[0], axis=-1))
                > max(_MAX_JOINT_SPEED_M_S * clip.frame_time_s, _MIN_IMPOSSIBLE_JUMP_M))
        else:
            skip = bool(skip_first_frame)
        if skip:
            if clip.num_frames < 2:
                raise BvhError(f'{clip.source}: cannot skip the first frame of a '
                               f'{clip.num_frames}-frame clip')
            positions, frames_axes = positions[1:], frames_axes[1:]
        if positions.shape[0] == 0:
            raise BvhError(f'{clip.source}: the clip has no frames')

        bvh_rest = unit_m * (clip.rest_positions()[indices] @ c.T)
        for joint, parent in enumerate(PARENTS):
            if parent >= 0 and np.linalg.norm(bvh_rest[joint] - bvh_rest[parent]) < 1e-6:
                raise BvhError(
                    f'{clip.source}: mapped joints {JOINT_NAMES[parent]} -> {names[parent]} '
                    f'and {JOINT_NAMES[joint]} -> {names[joint]} are at the same place in the '
                    f'rest pose (a zero-length segment); map one of them to another joint '
                    f'with joint_map')
        bvh_offsets = np.zeros_like(bvh_rest)
        for joint, parent in enumerate(PARENTS):
            if parent >= 0:
                bvh_offsets[joint] = bvh_rest[joint] - bvh_rest[parent]
        skeleton = _canonical_skeleton(bvh_offsets, clip.source)
        corrections = _rest_corrections(skeleton.offsets, bvh_offsets)
        local = _fit_local_rotations(skeleton, positions, frames_axes @ corrections)
        return cls(skeleton=skeleton, joint_positions=positions, local_rotations=local,
                   frame_time_s=clip.frame_time_s, bvh_joint_names=names,
                   skipped_first_frame=skip, source=clip.source)

    @property
    def fps(self) -> float:
        """Frames per second."""
        return 1.0 / self.frame_time_s

    @property
    def num_frames(self) -> int:
        """Number of frames F (after any skipped T-pose frame)."""
        return self.joint_positions.shape[0]

    @property
    def duration_s(self) -> float:
        """Seconds covered: ``num_frames * frame_time_s`` (each frame lasts one frame time)."""
        return self.num_frames * self.frame_time_s

    @property
    def root_positions(self) -> np.ndarray:
        """(F, 3) metres, world frame: the pelvis (mapped BVH root) path."""
        return self.joint_positions[:, 0]

    @property
    def joint_map(self) -> dict[str, str]:
        """Our joint name -> the BVH joint name it was mapped to."""
        return dict(zip(JOINT_NAMES, self.bvh_joint_names, strict=True))

    def frame_index(self, time_s) -> np.ndarray | int:
        """Index of the frame at or before ``time_s`` seconds (clamped to the clip).

        Frame k covers ``[k, k + 1) * frame_time_s``; times are measured from the first kept
        frame. Accepts a scalar or an array of times (returns the same shape).
        """
        time = np.asarray(time_s, dtype=np.float64)
        # The small tolerance keeps t = k * frame_time_s on frame k despite rounding.
        index = np.floor(time / self.frame_time_s + 1e-9).astype(np.int64)
        index = np.clip(index, 0, self.num_frames - 1)
        return int(index) if index.ndim == 0 else index

    def sample(self, time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose at a time: the frame at or before ``time_s`` (clamped), no interpolation.

        Returns:
            root_position: (3,) metres, world frame.
            local_rotations: (16, 3, 3) fitted local rotations (see ``local_rotations``).
            joint_positions: (16, 3) metres, world frame, the BVH's own positions.
        """
        k = self.frame_index(time_s)
        return self.joint_positions[k, 0], self.local_rotations[k], self.joint_positions[k]

    def resampled(self, fps: float) -> 'BvhMotion':
        """The motion at another frame rate, by nearest-frame hold (no interpolation).

        Each new frame k, at time ``k / fps``, takes the source frame at or before that time.
        The new clip has ``floor(duration_s * fps)`` frames (at least 1) at times ``k / fps``.
        """
        if not (math.isfinite(fps) and fps > 0.0):
            raise BvhError(f'{self.source}: target fps must be positive, got {fps!r}')
        count = max(1, int(math.floor(self.duration_s * fps + 1e-9)))
        picks = self.frame_index(np.arange(count) / fps)
        return BvhMotion(skeleton=self.skeleton, joint_positions=self.joint_positions[picks],
                         local_rotations=self.local_rotations[picks], frame_time_s=1.0 / fps,
                         bvh_joint_names=self.bvh_joint_names,
                         skipped_first_frame=self.skipped_first_frame, source=self.source)

    def fitted_positions(self) -> np.ndarray:
        """(F, 16, 3) metres: our skeleton's FK with ``root_positions`` and the fitted rotations.

        The segment vectors along the limb chains equal those of ``joint_positions``; the
        positions are approximate across the connector joints (see the module docstring).
        """
        positions, _ = self.skeleton.forward_kinematics(self.root_positions,
                                                        self.local_rotations)
        return positions


# Our limb segments in the canonical T-pose: (child joint, unit direction of its rest offset).
_LIMB_DIRECTIONS: dict[str, tuple[float, float, float]] = {
    'l_elbow': (0.0, 1.0, 0.0), 'l_wrist': (0.0, 1.0, 0.0),
    'r_elbow': (0.0, -1.0, 0.0), 'r_wrist': (0.0, -1.0, 0.0),
    'l_knee': (0.0, 0.0, -1.0), 'l_ankle': (0.0, 0.0, -1.0),
    'r_knee': (0.0, 0.0, -1.0), 'r_ankle': (0.0, 0.0, -1.0),
}
# Torso: the mirror pairs (right, left) made level and square (both at the mean forward and
# vertical offset of the BVH's two, each at its own BVH length), and the segments made
# vertical (their BVH length straight up).
_TORSO_PAIRS: tuple[tuple[str, str], ...] = (('r_hip', 'l_hip'), ('r_shoulder', 'l_shoulder'))
_TORSO_VERTICAL: tuple[str, ...] = ('chest', 'neck', 'head')


def _canonical_skeleton(bvh_offsets: np.ndarray, source: str) -> Skeleton:
    """Our skeleton with the BVH's bone lengths in the canonical T-pose (see module docstring).

    Args:
        bvh_offsets: (16, 3) metres, our axes: each mapped joint's rest-pose position relative
            to its mapped parent in the BVH's zero-rotation pose (entry 0 unused).
        source: the BVH file, for error messages.

    Returns:
        The skeleton; its pelvis height puts the lower ankle of the T-pose on z = 0.
    """
    offsets = np.array(bvh_offsets, dtype=np.float64)
    offsets[0] = 0.0
    lengths = np.linalg.norm(offsets, axis=1)
    for name, direction in _LIMB_DIRECTIONS.items():
        joint = JOINT_INDEX[name]
        offsets[joint] = lengths[joint] * np.asarray(direction)
    for right, left in _TORSO_PAIRS:
        pair = [JOINT_INDEX[right], JOINT_INDEX[left]]
        forward, up = offsets[pair][:, [0, 2]].mean(axis=0)
        for joint, side in zip(pair, (-1.0, 1.0), strict=True):
            lateral_squared = lengths[joint] ** 2 - forward ** 2 - up ** 2
            if lateral_squared < 1e-6:
                raise BvhError(
                    f'{source}: cannot make the mapped {right} and {left} level and square '
                    f'at their rest lengths (the pair is far from mirror-symmetric about '
                    f'the sagittal plane); check the joint map')
            offsets[joint] = (forward, side * math.sqrt(lateral_squared), up)
    for name in _TORSO_VERTICAL:
        joint = JOINT_INDEX[name]
        offsets[joint] = (0.0, 0.0, lengths[joint])
    rest = Skeleton(offsets=offsets, pelvis_height=0.0).rest_positions()
    lowest_ankle = min(rest[JOINT_INDEX['r_ankle'], 2], rest[JOINT_INDEX['l_ankle'], 2])
    return Skeleton(offsets=offsets, pelvis_height=float(-lowest_ankle))


def _minimal_rotation(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``source`` onto unit vector ``target``."""
    axis = np.cross(source, target)
    cosine = float(np.dot(source, target))
    if cosine < -1.0 + 1e-12:
        # Opposite vectors: half a turn about any axis normal to them.
        helper = np.eye(3)[int(np.argmin(np.abs(source)))]
        axis = np.cross(source, helper)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    cross = np.array([[0.0, -axis[2], axis[1]],
                      [axis[2], 0.0, -axis[0]],
                      [-axis[1], axis[0], 0.0]])
    return np.eye(3) + cross + cross @ cross / (1.0 + cosine)


def _rest_corrections(offsets: np.ndarray, bvh_offsets: np.ndarray) -> np.ndarray:
    """(16, 3, 3) per joint, the constant rotation ``Q_j`` from our rest frame to the BVH's.

    ``Q_j`` takes the rest directions of joint j's children in our canonical skeleton onto
    their directions in the BVH's rest pose: the minimal rotation for one child, the best-fit
    (Wahba) rotation for several. A leaf takes its parent's correction.
    """
    corrections = np.empty((NUM_JOINTS, 3, 3))
    for joint, parent in enumerate(PARENTS):
        kids = [c for c, p in enumerate(PARENTS) if p == joint]
        if not kids:
            corrections[joint] = corrections[parent]
            continue
        ours = offsets[kids] / np.linalg.norm(offsets[kids], axis=1)[:, None]
        theirs = bvh_offsets[kids] / np.linalg.norm(bvh_offsets[kids], axis=1)[:, None]
        if len(kids) == 1:
            corrections[joint] = _minimal_rotation(ours[0], theirs[0])
        else:
            corrections[joint] = best_fit_rotation(ours, theirs)
    return corrections


def _fit_local_rotations(skeleton: Skeleton, positions: np.ndarray,
                         frames_axes: np.ndarray) -> np.ndarray:
    """Fit our model's local rotations to the mapped BVH joints.

    Args:
        skeleton: our skeleton; its rest offsets are the source vectors.
        positions: (F, 16, 3) metres, world frame, the mapped joints' positions.
        frames_axes: (F, 16, 3, 3) reference global frames in our world axes: the mapped BVH
            joints' frames re-based on our rest pose, ``G_j @ Q_j``.

    Returns:
        (F, 16, 3, 3) local rotations (entry 0 global).
    """
    num_frames = positions.shape[0]
    children = [[c for c, p in enumerate(PARENTS) if p == j] for j in range(NUM_JOINTS)]
    global_rotations = np.empty((num_frames, NUM_JOINTS, 3, 3))
    for joint in range(NUM_JOINTS):
        kids = children[joint]
        # Directions, not raw vectors: Wahba weights a vector pair by its squared length, and
        # the segments (0.1-0.45 m) would otherwise be outweighed by the unit frame axes.
        source = skeleton.offsets[kids] / np.linalg.norm(skeleton.offsets[kids], axis=1)[:, None]
        target = positions[:, kids] - positions[:, joint, None]
        target = target / np.linalg.norm(target, axis=-1, keepdims=True)
        # The reference frame axes: source the unit axes, target the columns of G_j @ Q_j.
        source = np.concatenate([source, np.eye(3)])
        target = np.concatenate([target, np.swapaxes(frames_axes[:, joint], -1, -2)], axis=1)
        weights = np.concatenate([np.ones(len(kids)), np.full(3, _FRAME_AXES_WEIGHT)])
        global_rotations[:, joint] = best_fit_rotation(
            np.broadcast_to(source, target.shape), target, np.broadcast_to(
                weights, target.shape[:-1]))
    local = global_rotations.copy()
    for joint, parent in enumerate(PARENTS):
        if parent >= 0:
            local[:, joint] = np.swapaxes(global_rotations[:, parent], -1, -2) @ \
                global_rotations[:, joint]
    return local
