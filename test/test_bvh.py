"""Tests for stereo_mocap.core.body.bvh: parser, BVH forward kinematics, playback on our skeleton.

The reference forward kinematics here is deliberately written separately from the module (a
scalar loop of 4x4 homogeneous matrices built with math.cos/sin) so that the two can check each
other. The shared CMU clips live outside the repository, in ../shared/data/real/cmu_mocap_bvh.
"""

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from stereo_mocap.core.body.bvh import (
    CMU_UNIT_M,
    BvhClip,
    BvhMotion,
    parse_bvh,
    read_bvh,
)
from stereo_mocap.core.body.skeleton import JOINT_INDEX, JOINT_NAMES, SEGMENTS
from stereo_mocap.core.errors import BvhError

DATA_DIR = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'real' / 'cmu_mocap_bvh'
CLIPS = {
    '01_01': '01_01_forward_jumps_turn_around.bvh',
    '02_01': '02_01_walk.bvh',
    '131_01': '131_01_start_walk_stop_mj_style.bvh',
    'run': 'run_excerpt_npybvh_example.bvh',
}
MB_CLIPS = ('01_01', '02_01', 'run')


def clip_path(key: str) -> Path:
    path = DATA_DIR / CLIPS[key]
    if not path.is_file():
        # Never skip: a missing data folder must show up as a failure.
        pytest.fail(f'shared CMU BVH clip missing: {path} (expected the shared data folder '
                    f'next to the repository, see shared/data/real/SOURCES.md section 2)')
    return path


@functools.cache
def load_clip(key: str) -> BvhClip:
    return read_bvh(clip_path(key))


@functools.cache
def load_motion(key: str) -> BvhMotion:
    return BvhMotion.from_file(clip_path(key))


def check_frames(clip: BvhClip) -> np.ndarray:
    """A spread of about 40 frames, always including the first two and the last."""
    step = max(1, clip.num_frames // 40)
    return np.unique(np.r_[0, 1, np.arange(0, clip.num_frames, step), clip.num_frames - 1])


# --- independent reference FK -----------------------------------------------------------------

def _homogeneous_rotation(axis: str, degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    if axis == 'X':
        block = [[1, 0, 0], [0, c, -s], [0, s, c]]
    elif axis == 'Y':
        block = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    else:
        block = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m = np.eye(4)
    m[:3, :3] = block
    return m


def _homogeneous_translation(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[0, 3], m[1, 3], m[2, 3] = x, y, z
    return m


def reference_fk(clip: BvhClip, frame: int) -> np.ndarray:
    """(J, 3) joint positions of one frame, file units and axes, joint by joint."""
    world = []
    column = 0
    for joint, parent in enumerate(clip.parents):
        translation = list(clip.offsets[joint])
        rotation = np.eye(4)
        for name in clip.channels[joint]:
            value = float(clip.motion[frame, column])
            column += 1
            if name.endswith('position'):
                translation['XYZ'.index(name[0])] += value
            else:
                rotation = rotation @ _homogeneous_rotation(name[0], value)
        local = _homogeneous_translation(*translation) @ rotation
        world.append(local if parent < 0 else world[parent] @ local)
    return np.array([m[:3, 3] for m in world])


def to_metres_z_up(points_bvh: np.ndarray) -> np.ndarray:
    """CMU BVH (x left, y up, z forward) in CMU units -> ours (x forward, y left, z up), m."""
    p = np.asarray(points_bvh) * CMU_UNIT_M
    return np.stack([p[..., 2], p[..., 0], p[..., 1]], axis=-1)


# --- the parser on hand-written files ---------------------------------------------------------

def tiny_bvh(root_channels: str, row: str, child_channels: str = 'Zrotation Yrotation Xrotation',
             line_end: str = '\n') -> str:
    lines = [
        'HIERARCHY',
        'ROOT root',
        '{',
        '\tOFFSET 0.0 0.0 0.0',
        f'\tCHANNELS 6 Xposition Yposition Zposition {root_channels}',
        '\tJOINT child',
        '\t{',
        'OFFSET\t1 0 0',                  # at column 0 with a tab, as in the 131_01 file
        f'CHANNELS 3 {child_channels}',
        '\t\tEnd Site',
        '\t\t{',
        '\t\t\tOFFSET 1.0 0.0 0.0',
        '\t\t}',
        '\t}',
        '}',
        'MOTION',
        'Frames: 1',
        'Frame Time: 0.0083333',
        row,
    ]
    return line_end.join(lines) + line_end


def write(tmp_path: Path, text: str, name: str = 'tiny.bvh') -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode())
    return path


def test_tiny_root_z_rotation_moves_child(tmp_path):
    # Root at (1, 2, 3), Zrotation 90 at the root: the child at offset (1, 0, 0) goes to
    # (1, 3, 3); the child's own Zrotation 90 turns the end site offset (1, 0, 0) by 180
    # degrees in total, but the end site is not a joint, so only the two joints are reported.
    text = tiny_bvh('Zrotation Yrotation Xrotation', '1 2 3 90 0 0 90 0 0')
    clip = read_bvh(write(tmp_path, text))
    assert clip.joint_names == ('root', 'child')
    assert clip.parents == (-1, 0)
    assert clip.channels[0] == ('Xposition', 'Yposition', 'Zposition',
                                'Zrotation', 'Yrotation', 'Xrotation')
    np.testing.assert_allclose(clip.offsets, [[0, 0, 0], [1, 0, 0]])
    assert clip.frame_time_s == pytest.approx(0.0083333)
    assert len(clip.end_sites) == 1 and clip.end_sites[0][0] == 1
    positions, rotations = clip.forward_kinematics()
    assert positions.shape == (1, 2, 3) and rotations.shape == (1, 2, 3, 3)
    np.testing.assert_allclose(positions[0], [[1, 2, 3], [1, 3, 3]], atol=1e-12)
    # The child's frame is turned 180 degrees about z in total.
    np.testing.assert_allclose(rotations[0, 1], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_tiny_channel_order_is_respected(tmp_path):
    # Same numbers (first rotation column 90, second 0, third 90), different channel orders.
    # Zrotation Yrotation Xrotation: Rz(90) @ Rx(90) @ (1, 0, 0) = Rz(90) @ (1, 0, 0) = (0, 1, 0).
    # Xrotation Yrotation Zrotation: Rx(90) @ Rz(90) @ (1, 0, 0) = Rx(90) @ (0, 1, 0) = (0, 0, 1).
    zyx = read_bvh(write(tmp_path, tiny_bvh('Zrotation Yrotation Xrotation',
                                            '0 0 0 90 0 90 0 0 0'), 'zyx.bvh'))
    xyz = read_bvh(write(tmp_path, tiny_bvh('Xrotation Yrotation Zrotation',
                                            '0 0 0 90 0 90 0 0 0'), 'xyz.bvh'))
    np.testing.assert_allclose(zyx.forward_kinematics()[0][0, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(xyz.forward_kinematics()[0][0, 1], [0, 0, 1], atol=1e-12)
    # A lone Yrotation of 90 sends (1, 0, 0) to (0, 0, -1) (right-handed).
    y_only = parse_bvh(tiny_bvh('Zrotation Yrotation Xrotation', '0 0 0 0 90 0 0 0 0'))
    np.testing.assert_allclose(y_only.forward_kinematics()[0][0, 1], [0, 0, -1], atol=1e-12)


def test_tiny_three_joints_and_mixed_line_ends(tmp_path):
    text = tiny_bvh('Zrotation Yrotation Xrotation', '1 2 3 90 0 0 90 0 0').replace(
        '\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 1.0 0.0 0.0\n\t\t}',
        '\t\tJOINT grandchild\n\t\t{\n\t\t\tOFFSET 1.0 0.0 0.0\n'
        '\t\t\tCHANNELS 1 Xposition\n\t\t\tEnd Site { OFFSET 0 0 1 }\n\t\t}')
    text = text.replace('Frames: 1\n', 'Frames: 2\r\n').replace('\n1 2 3', '\r1 2 3')
    text = text.replace('90 0 0\n', '90 0 0 0.5\r\n1 2 3 0 0 0 0 0 0 0\n')
    clip = read_bvh(write(tmp_path, text))
    assert clip.joint_names == ('root', 'child', 'grandchild')
    assert clip.parents == (-1, 0, 1)
    positions, _ = clip.forward_kinematics()
    # Frame 0: root turns 90 about z, child another 90: the grandchild offset (1 + 0.5, 0, 0)
    # points along -x from the child at (1, 3, 3).
    np.testing.assert_allclose(positions[0], [[1, 2, 3], [1, 3, 3], [-0.5, 3, 3]], atol=1e-12)
    np.testing.assert_allclose(positions[1], [[1, 2, 3], [2, 2, 3], [3, 2, 3]], atol=1e-12)
    # Frame selection.
    np.testing.assert_allclose(clip.forward_kinematics(1)[0][0], positions[1])
    np.testing.assert_allclose(clip.forward_kinematics([1, 0])[0], positions[::-1])


# --- malformed files --------------------------------------------------------------------------

GOOD = tiny_bvh('Zrotation Yrotation Xrotation', '1 2 3 90 0 0 90 0 0')


@pytest.mark.parametrize(('text', 'line', 'words'), [
    (GOOD.split('MOTION')[0], 15, ['end of file', 'MOTION']),
    (GOOD.replace('1 2 3 90 0 0 90 0 0', '1 2 3 90 0 0 90 0'), 19,
     ['expected 9 channel values', 'found 8']),
    (GOOD.replace('1 2 3 90 0 0 90 0 0', '1 2 3 90 x7 0 90 0 0'), 19,
     ['expected a number', "'x7'"]),
    (GOOD.replace('\t\t}\n\t}\n}\n', '\t\t}\n\t}\n'), 15, ["'}' closing ROOT root",
                                                          'unbalanced']),
    (GOOD.replace('\t}\n}\n', '\t}\n}\n}\n'), 16, ['expected MOTION', "'}'"]),
    (GOOD.replace('OFFSET\t1 0 0', 'OFFSET\t1 zero 0'), 8, ['OFFSET y of JOINT child', "'zero'"]),
    (GOOD.replace('CHANNELS 3 Zrotation', 'CHANNELS 3 Zrot'), 9, ['channel name', "'Zrot'"]),
    (GOOD.replace('Frames: 1', 'Frames: 2'), 19, ['expected 2 frame rows', 'found 1']),
    (GOOD.replace('Frame Time: 0.0083333', 'Frame Time: 0'), 18, ['positive frame time']),
    (GOOD.replace('HIERARCHY', 'HIERARCH'), 1, ["'HIERARCHY'"]),
])
def test_malformed_files_name_file_and_line(tmp_path, text, line, words):
    path = write(tmp_path, text, 'broken.bvh')
    with pytest.raises(BvhError) as caught:
        read_bvh(path)
    message = str(caught.value)
    assert str(path) in message
    assert f'line {line}:' in message, message
    for word in words:
        assert word in message, message


def test_missing_file_raises_bvh_error(tmp_path):
    with pytest.raises(BvhError, match='cannot read'):
        read_bvh(tmp_path / 'nope.bvh')


# --- the shared CMU clips ---------------------------------------------------------------------

@pytest.mark.parametrize('key', CLIPS)
def test_clip_header_facts(key):
    clip = load_clip(key)
    assert len(clip.joint_names) == 31
    assert clip.motion.shape[1] == 96
    assert clip.channels[0] == ('Xposition', 'Yposition', 'Zposition',
                                'Zrotation', 'Yrotation', 'Xrotation')
    assert clip.fps == pytest.approx(120.0, rel=1e-4)
    assert clip.num_frames == {'01_01': 2752, '02_01': 344, '131_01': 994, 'run': 75}[key]


@pytest.mark.parametrize('key', CLIPS)
def test_vectorised_fk_matches_reference_fk(key):
    clip = load_clip(key)
    frames = check_frames(clip)
    positions, rotations = clip.forward_kinematics(frames)
    expected = np.array([reference_fk(clip, int(f)) for f in frames])
    np.testing.assert_allclose(positions, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, -1, -2),
                               np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12)


@pytest.mark.parametrize('key', CLIPS)
def test_playback_reproduces_bvh_positions(key):
    clip, motion = load_clip(key), load_motion(key)
    first = 1 if motion.skipped_first_frame else 0
    assert motion.num_frames == clip.num_frames - first
    indices = [clip.joint_names.index(name) for name in motion.bvh_joint_names]
    frames = check_frames(clip)
    frames = frames[frames >= first]
    expected = to_metres_z_up(np.array([reference_fk(clip, int(f))[indices] for f in frames]))
    np.testing.assert_allclose(motion.joint_positions[frames - first], expected, atol=1e-3)
    np.testing.assert_allclose(motion.root_positions, motion.joint_positions[:, 0])


def test_t_pose_first_frame_detection():
    for key in MB_CLIPS:
        assert load_motion(key).skipped_first_frame, key
    assert not load_motion('131_01').skipped_first_frame
    forced = BvhMotion.from_file(clip_path('02_01'), skip_first_frame=False)
    assert not forced.skipped_first_frame and forced.num_frames == 344
    forced = BvhMotion.from_file(clip_path('131_01'), skip_first_frame=True)
    assert forced.skipped_first_frame and forced.num_frames == 993


def test_builtin_joint_maps_chosen_by_names():
    assert load_motion('02_01').joint_map['chest'] == 'Spine1'
    assert load_motion('02_01').joint_map['neck'] == 'Neck1'
    assert load_motion('02_01').joint_map['l_wrist'] == 'LeftHand'
    assert load_motion('131_01').joint_map['chest'] == 'Chest2'
    assert load_motion('131_01').joint_map['l_shoulder'] == 'LeftShoulder'
    for key in CLIPS:
        rest = load_motion(key).skeleton.rest_positions()
        # Chest, neck and head are distinct points, stacked upwards.
        assert rest[JOINT_INDEX['chest'], 2] + 0.05 < rest[JOINT_INDEX['neck'], 2]
        assert rest[JOINT_INDEX['neck'], 2] + 0.05 < rest[JOINT_INDEX['head'], 2]


def _path_offsets(clip: BvhClip, upper: str, lower: str) -> list[np.ndarray]:
    """Offsets of the BVH joints from ``upper`` (excluded) down to ``lower`` (included)."""
    top, joint, offsets = clip.joint_names.index(upper), clip.joint_names.index(lower), []
    while joint != top:
        offsets.append(clip.offsets[joint])
        joint = clip.parents[joint]
    return offsets


@pytest.mark.parametrize('key', CLIPS)
def test_rigid_segments_keep_their_length(key):
    clip, motion = load_clip(key), load_motion(key)
    names = motion.bvh_joint_names
    # A mapped segment is rigid when exactly one BVH segment with a non-zero offset lies on it
    # (zero-offset connectors only rotate it). That is every segment except pelvis-chest, which
    # spans two spine segments.
    rigid = [(p, c) for p, c in SEGMENTS
             if sum(np.linalg.norm(o) > 0 for o in _path_offsets(clip, names[p], names[c])) == 1]
    assert set(SEGMENTS) - set(rigid) == {(JOINT_INDEX['pelvis'], JOINT_INDEX['chest'])}
    positions = motion.joint_positions
    for parent, child in rigid:
        lengths = np.linalg.norm(positions[:, child] - positions[:, parent], axis=-1)
        assert np.ptp(lengths) < 1e-6, (JOINT_NAMES[child], np.ptp(lengths))
        assert lengths[0] == pytest.approx(motion.skeleton.bone_lengths[child], abs=1e-6)


def _horizontal_steps(motion: BvhMotion) -> np.ndarray:
    return np.linalg.norm(np.diff(motion.root_positions[:, :2], axis=0), axis=1)


def _heading_deg(motion: BvhMotion) -> np.ndarray:
    """Unwrapped heading of the forward direction (perpendicular to the hip line), degrees."""
    left = (motion.joint_positions[:, JOINT_INDEX['l_hip']]
            - motion.joint_positions[:, JOINT_INDEX['r_hip']])
    forward = np.cross(left, [0.0, 0.0, 1.0])
    return np.degrees(np.unwrap(np.arctan2(forward[:, 1], forward[:, 0])))


def test_sources_facts_walk_02_01():
    # SOURCES.md: "FK, 30 fps, frame 1 skipped": straight walk, 3.3 m path, median hip speed
    # 1.16 m/s; hip height at stance 16-17 CMU units, about 0.9 m.
    motion = load_motion('02_01').resampled(30.0)
    steps = _horizontal_steps(motion)
    assert steps.sum() == pytest.approx(3.3, abs=0.3)
    assert np.median(steps) * 30.0 == pytest.approx(1.16, abs=0.15)
    assert np.median(motion.root_positions[:, 2]) == pytest.approx(0.93, abs=0.07)
    # Axes: the walker moves forward (x of the body frame, from the hip line) and z is up.
    velocity = np.diff(motion.root_positions[:, :2], axis=0)
    heading = np.radians(_heading_deg(motion)[:-1])
    along = velocity[:, 0] * np.cos(heading) + velocity[:, 1] * np.sin(heading)
    assert np.all(along > 0.5 * np.linalg.norm(velocity, axis=1))
    head, ankle = JOINT_INDEX['head'], JOINT_INDEX['l_ankle']
    assert np.all(motion.joint_positions[:, head, 2] > motion.joint_positions[:, ankle, 2] + 1.0)


def test_sources_facts_131_01_and_01_01_and_run():
    # 131_01: a deep lunge/crouch, "hip down to 0.49 m" (the Hips joint above the BVH floor).
    lunge = load_motion('131_01').resampled(30.0)
    assert lunge.root_positions[:, 2].min() == pytest.approx(0.49, abs=0.05)
    assert np.median(lunge.root_positions[:, 2]) == pytest.approx(0.9, abs=0.07)
    # 01_01: turns around, a 191 degree heading change (span of the unwrapped heading).
    jumps = load_motion('01_01').resampled(30.0)
    heading = _heading_deg(jumps)
    assert np.ptp(heading) == pytest.approx(191.0, abs=15.0)
    assert _horizontal_steps(jumps).sum() == pytest.approx(11.0, abs=1.0)
    # Run excerpt: median hip speed 5.8 m/s.
    run = load_motion('run').resampled(30.0)
    assert np.median(_horizontal_steps(run)) * 30.0 == pytest.approx(5.8, abs=0.5)


# --- our canonical rest pose and the fitted rotations ----------------------------------------

# Our limb segments (parent, child) and their direction in our T-pose (skeleton.py convention).
LIMB_DIRECTIONS = {
    ('l_shoulder', 'l_elbow'): (0.0, 1.0, 0.0), ('l_elbow', 'l_wrist'): (0.0, 1.0, 0.0),
    ('r_shoulder', 'r_elbow'): (0.0, -1.0, 0.0), ('r_elbow', 'r_wrist'): (0.0, -1.0, 0.0),
    ('l_hip', 'l_knee'): (0.0, 0.0, -1.0), ('l_knee', 'l_ankle'): (0.0, 0.0, -1.0),
    ('r_hip', 'r_knee'): (0.0, 0.0, -1.0), ('r_knee', 'r_ankle'): (0.0, 0.0, -1.0),
}
# Single-child joints: their child and their child's direction in our T-pose.
SINGLE_CHILD = {parent: (child, direction) for (parent, child), direction in
                LIMB_DIRECTIONS.items()} | {'neck': ('head', (0.0, 0.0, 1.0))}
LEAF_PARENT = {'head': 'neck', 'l_wrist': 'l_elbow', 'r_wrist': 'r_elbow',
               'l_ankle': 'l_knee', 'r_ankle': 'r_knee'}
LIMB_CHAINS = (('r_shoulder', 'r_elbow', 'r_wrist'), ('l_shoulder', 'l_elbow', 'l_wrist'),
               ('r_hip', 'r_knee', 'r_ankle'), ('l_hip', 'l_knee', 'l_ankle'))


def bvh_rest_vector(clip: BvhClip, motion: BvhMotion, parent: str, child: str) -> np.ndarray:
    """Metres, our axes: mapped child minus mapped parent in the BVH's zero-rotation pose.

    With every rotation at zero the vector is just the sum of the file's offsets on the path.
    """
    names = motion.joint_map
    return to_metres_z_up(np.sum(_path_offsets(clip, names[parent], names[child]), axis=0))


def minimal_rotation(source, target) -> np.ndarray:
    """The smallest rotation turning direction ``source`` onto direction ``target``."""
    source = np.asarray(source) / np.linalg.norm(source)
    target = np.asarray(target) / np.linalg.norm(target)
    axis = np.cross(source, target)
    angle = math.atan2(np.linalg.norm(axis), float(source @ target))
    if angle < 1e-12:
        return np.eye(3)
    # Axis-angle form: cos(a) I + sin(a) [k]x + (1 - cos(a)) k k^T about the unit axis k.
    k = axis / np.linalg.norm(axis)
    k_cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return (math.cos(angle) * np.eye(3) + math.sin(angle) * k_cross
            + (1.0 - math.cos(angle)) * np.outer(k, k))


def rest_correction(clip: BvhClip, motion: BvhMotion, joint: str) -> np.ndarray:
    """``Q_j`` of a single-child or leaf joint: our rest child direction -> the BVH's."""
    joint = LEAF_PARENT.get(joint, joint)
    child, direction = SINGLE_CHILD[joint]
    return minimal_rotation(direction, bvh_rest_vector(clip, motion, joint, child))


def bvh_global_frames(clip: BvhClip, motion: BvhMotion, frames=None) -> np.ndarray:
    """(F, 16, 3, 3) the mapped BVH joints' global frames in our axes, for motion frames."""
    first = 1 if motion.skipped_first_frame else 0
    frames = np.arange(motion.num_frames) if frames is None else np.asarray(frames)
    _, bvh_frames = clip.forward_kinematics(frames + first)
    indices = [clip.joint_names.index(name) for name in motion.bvh_joint_names]
    # Rows/columns permuted as for points: world = (z, x, y) of the BVH axes.
    perm = [2, 0, 1]
    return bvh_frames[:, indices][..., perm, :][..., :, perm]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors along the last axis, degrees."""
    cosine = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


@pytest.mark.parametrize('key', CLIPS)
def test_rest_pose_is_our_t_pose_with_bvh_bone_lengths(key):
    clip, motion = load_clip(key), load_motion(key)
    rest = motion.skeleton.rest_positions()
    lengths = motion.skeleton.bone_lengths
    for (parent, child), direction in LIMB_DIRECTIONS.items():
        length = np.linalg.norm(bvh_rest_vector(clip, motion, parent, child))
        assert lengths[JOINT_INDEX[child]] == pytest.approx(length, abs=1e-9), child
        np.testing.assert_allclose(rest[JOINT_INDEX[child]] - rest[JOINT_INDEX[parent]],
                                   length * np.array(direction), rtol=0, atol=1e-9)
    # The torso too is canonical, and keeps the BVH's lengths: chest, neck and head straight
    # above the pelvis; hips and shoulders level and square (their line along y).
    for parent, child in SEGMENTS:
        expected = np.linalg.norm(bvh_rest_vector(clip, motion, JOINT_NAMES[parent],
                                                  JOINT_NAMES[child]))
        assert lengths[child] == pytest.approx(expected, abs=1e-9), JOINT_NAMES[child]
    for name in ('chest', 'neck', 'head'):
        np.testing.assert_allclose(rest[JOINT_INDEX[name], :2], 0.0, atol=1e-12)
    for side in ('hip', 'shoulder'):
        left, right = rest[JOINT_INDEX[f'l_{side}']], rest[JOINT_INDEX[f'r_{side}']]
        np.testing.assert_allclose(left[[0, 2]], right[[0, 2]], atol=1e-12)
        assert left[1] > 0.05 and right[1] < -0.05
    # The pelvis stands above the lower ankle of the T-pose, which is on the floor.
    assert min(rest[JOINT_INDEX['r_ankle'], 2], rest[JOINT_INDEX['l_ankle'], 2]) == \
        pytest.approx(0.0, abs=1e-12)
    assert motion.skeleton.pelvis_height == pytest.approx(0.9, abs=0.1)


@pytest.mark.parametrize('key', CLIPS)
def test_fitted_rotations(key):
    motion = load_motion(key)
    rotations = motion.local_rotations
    assert rotations.shape == (motion.num_frames, 16, 3, 3)
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, -1, -2),
                               np.broadcast_to(np.eye(3), rotations.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
    fitted = motion.fitted_positions()
    truth = motion.joint_positions
    np.testing.assert_allclose(fitted[:, 0], truth[:, 0], atol=1e-12)
    # Every limb segment vector (and neck-head) of our FK equals the BVH's within 1 mm in
    # every frame: from our straight T-pose the fitted rotations reach the BVH's bent limbs
    # (the torso's rigid-body compromise moves whole limbs, see the module docstring, but not
    # their shape).
    for parent, child in list(LIMB_DIRECTIONS) + [('neck', 'head')]:
        p, c = JOINT_INDEX[parent], JOINT_INDEX[child]
        error = (fitted[:, c] - fitted[:, p]) - (truth[:, c] - truth[:, p])
        assert np.abs(error).max() < 1e-3, (child, np.abs(error).max())
    # The connector compromise stays bounded (measured max 10.3 cm, on 131_01's lunge).
    assert np.linalg.norm(fitted - truth, axis=-1).max() < 0.12


@pytest.mark.parametrize('key', CLIPS)
def test_fitted_frames_follow_bvh_frames_off_the_torso(key):
    # Every joint but the pelvis and chest has one child reached through one BVH segment (or
    # is a leaf), so its fitted global frame must be the mapped BVH joint's own frame G_j,
    # twist included, re-based on our rest pose by the constant correction Q_j (a leaf takes
    # its parent's): G_j @ Q_j.
    clip, motion = load_clip(key), load_motion(key)
    frames = check_frames(clip)
    frames = frames[frames < motion.num_frames]
    bvh = bvh_global_frames(clip, motion, frames)
    _, fitted = motion.skeleton.forward_kinematics(motion.root_positions[frames],
                                                   motion.local_rotations[frames])
    for name in list(SINGLE_CHILD) + list(LEAF_PARENT):
        j = JOINT_INDEX[name]
        expected = bvh[:, j] @ rest_correction(clip, motion, name)
        np.testing.assert_allclose(fitted[:, j], expected, atol=1e-6, err_msg=name)


@pytest.mark.parametrize('key', CLIPS)
def test_twist_of_bent_limbs_follows_bvh(key):
    # Where the elbow (knee) is bent, the limb's plane fixes the twist of the upper segment:
    # its normal, read in the fitted shoulder (hip) frame, must be where the BVH's re-based
    # frame has it. A twist error would turn it about the upper-arm (thigh) axis.
    clip, motion = load_clip(key), load_motion(key)
    bvh = bvh_global_frames(clip, motion)
    _, fitted = motion.skeleton.forward_kinematics(motion.root_positions,
                                                   motion.local_rotations)
    truth = motion.joint_positions
    bent_frames = {}
    for top, middle, end in LIMB_CHAINS:
        t, m, e = JOINT_INDEX[top], JOINT_INDEX[middle], JOINT_INDEX[end]
        upper, lower = truth[:, m] - truth[:, t], truth[:, e] - truth[:, m]
        bent = angle_deg(upper, lower) > 20.0
        bent_frames[top] = int(bent.sum())
        normal = np.cross(upper[bent], lower[bent])
        ours = np.einsum('fji,fj->fi', fitted[bent, t], normal)
        theirs = np.einsum('fji,fj->fi', bvh[bent, t] @ rest_correction(clip, motion, top),
                           normal)
        if bent.any():
            assert angle_deg(ours, theirs).max() < 2.0, (top, angle_deg(ours, theirs).max())
    # Not vacuous: elbows and knees bend in every clip.
    assert min(bent_frames.values()) > 10, bent_frames


def test_sample_and_resample():
    motion = load_motion('02_01')
    dt = motion.frame_time_s
    assert motion.fps == pytest.approx(120.0, rel=1e-4)
    assert motion.duration_s == pytest.approx(343 * dt)
    root, local, joints = motion.sample(0.0)
    assert root.shape == (3,) and local.shape == (16, 3, 3) and joints.shape == (16, 3)
    np.testing.assert_array_equal(joints, motion.joint_positions[0])
    # At or before: 10.9 frames in is frame 10; exact frame times stay on their frame.
    np.testing.assert_array_equal(motion.sample(10.9 * dt)[2], motion.joint_positions[10])
    np.testing.assert_array_equal(motion.sample(11 * dt)[2], motion.joint_positions[11])
    np.testing.assert_array_equal(motion.sample(-1.0)[1], motion.local_rotations[0])
    np.testing.assert_array_equal(motion.sample(1e6)[0], motion.root_positions[-1])
    slow = motion.resampled(30.0)
    assert slow.num_frames == math.floor(motion.duration_s * 30.0 + 1e-9)
    assert slow.fps == pytest.approx(30.0)
    np.testing.assert_array_equal(slow.joint_positions[5], motion.joint_positions[20])
    np.testing.assert_array_equal(slow.local_rotations[5], motion.local_rotations[20])


# --- mapping errors and user maps -------------------------------------------------------------

def test_unmappable_skeleton_lists_missing_joints(tmp_path):
    path = write(tmp_path, GOOD, 'tiny.bvh')
    with pytest.raises(BvhError) as caught:
        BvhMotion.from_file(path)
    message = str(caught.value)
    for name in JOINT_NAMES:
        assert name in message
    assert 'root, child' in message          # the BVH joints available
    assert 'joint_map=' in message


def test_renamed_joint_is_reported_and_user_map_fixes_it(tmp_path):
    text = clip_path('02_01').read_text().replace('JOINT LeftHand\n', 'JOINT LeftPaw\n')
    path = write(tmp_path, text, 'renamed.bvh')
    with pytest.raises(BvhError) as caught:
        BvhMotion.from_file(path)
    message = str(caught.value)
    assert "cannot map our joints ['l_wrist']" in message
    assert 'LeftPaw' in message and "joint_map={'l_wrist': 'LeftHand', ...}" in message
    motion = BvhMotion.from_file(path, joint_map={'l_wrist': 'LeftPaw'})
    assert motion.joint_map['l_wrist'] == 'LeftPaw'
    np.testing.assert_allclose(motion.joint_positions, load_motion('02_01').joint_positions)
    # A user map can also re-choose a joint that the built-in map has.
    other = BvhMotion.from_file(clip_path('02_01'), joint_map={'chest': 'Spine'})
    assert other.joint_map['chest'] == 'Spine'
    spine = load_clip('02_01').joint_names.index('Spine')
    expected = to_metres_z_up(reference_fk(load_clip('02_01'), 1)[spine])
    np.testing.assert_allclose(other.joint_positions[0, JOINT_INDEX['chest']], expected,
                               atol=1e-9)


@pytest.mark.parametrize(('joint_map', 'words'), [
    ({'left_wrist': 'LeftHand'}, ['left_wrist', 'not our joint names']),
    ({'l_wrist': 'NoSuchJoint'}, ['NoSuchJoint', 'not in the file', "['l_wrist']"]),
    ({'neck': 'Neck'}, ['same place', 'neck -> Neck']),
    ({'l_elbow': 'RightForeArm'}, ['l_elbow -> RightForeArm', 'not below']),
])
def test_bad_user_maps(joint_map, words):
    with pytest.raises(BvhError) as caught:
        BvhMotion.from_file(clip_path('02_01'), joint_map=joint_map)
    for word in words:
        assert word in str(caught.value), str(caught.value)
