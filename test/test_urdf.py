"""The skeleton URDF: joint names = DOF_NAMES, committed file, independent kinematics check."""

import json
import math
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import yaml
from conftest import REPO_ROOT
from pytransform3d.urdf import UrdfTransformManager
from scipy.spatial.transform import Rotation

from stereo_mocap.core.body.joint_angles import (
    DEFAULT_TWIST_MIN_BEND_RAD,
    DOF_NAMES,
    JOINT_AXES,
    NUM_DOFS,
    JointAngleSolver,
)
from stereo_mocap.core.body.rotations import quaternion_to_matrix
from stereo_mocap.core.body.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, Skeleton
from stereo_mocap.core.body.urdf import main, skeleton_urdf
from stereo_mocap.core.scene.motions import MOTIONS, make_motion
from stereo_mocap.core.states import TrackState

SKELETON = Skeleton.from_height(1.75)
COMMITTED = REPO_ROOT / 'config' / 'urdf' / 'human.urdf'
TRACKED = np.full(NUM_JOINTS, TrackState.TRACKED)
POSITION_TOL_M = 1e-6


def parse(text):
    return ET.fromstring(text.split('\n', 1)[1])  # past the XML declaration


def test_revolute_joints_are_exactly_the_dofs():
    robot = parse(skeleton_urdf(SKELETON))
    joints = robot.findall('joint')
    revolute = [j for j in joints if j.get('type') == 'revolute']
    assert tuple(j.get('name') for j in revolute) == DOF_NAMES
    fixed = [j.get('name') for j in joints if j.get('type') == 'fixed']
    assert fixed == ['head_fixed', 'r_wrist_fixed', 'l_wrist_fixed', 'r_ankle_fixed',
                     'l_ankle_fixed']
    assert len(joints) == NUM_DOFS + 5
    for joint in revolute:
        axis = joint.get('name').rsplit('_', 1)[1]
        assert joint.find('axis').get('xyz') == {'x': '1 0 0', 'y': '0 1 0', 'z': '0 0 1'}[axis]
        limit = joint.find('limit')
        assert float(limit.get('lower')) == -math.pi and float(limit.get('upper')) == math.pi
        assert float(limit.get('effort')) > 0 and float(limit.get('velocity')) > 0


def test_links_tree_and_origins():
    robot = parse(skeleton_urdf(SKELETON))
    links = [link.get('name') for link in robot.findall('link')]
    assert len(set(links)) == len(links)
    assert set(JOINT_NAMES) <= set(links)
    children = {j.find('child').get('link') for j in robot.findall('joint')}
    assert set(links) - children == {'pelvis'}  # a single root
    by_child = {j.find('child').get('link'): j for j in robot.findall('joint')}
    for index, name in enumerate(JOINT_NAMES[1:], start=1):
        # Walk up from the joint's link to the parent joint's link: the first joint of the
        # chain carries the segment offset, the intermediate ones none.
        link, origins = name, []
        while link != JOINT_NAMES[PARENTS[index]]:
            joint = by_child[link]
            origins.append(np.array(joint.find('origin').get('xyz').split(), dtype=float))
            link = joint.find('parent').get('link')
        assert len(origins) == max(1, len(JOINT_AXES[index]))
        np.testing.assert_allclose(origins[-1], SKELETON.offsets[index], atol=1e-9)
        for origin in origins[:-1]:
            np.testing.assert_array_equal(origin, 0.0)


def test_prefix_applies_to_links_only():
    robot = parse(skeleton_urdf(SKELETON, name='person_2', prefix='p2/'))
    assert robot.get('name') == 'person_2'
    assert all(link.get('name').startswith('p2/') for link in robot.findall('link'))
    revolute = [j for j in robot.findall('joint') if j.get('type') == 'revolute']
    assert tuple(j.get('name') for j in revolute) == DOF_NAMES
    assert all(j.find('parent').get('link').startswith('p2/') for j in robot.findall('joint'))


def test_committed_urdf_is_the_generator_output(capsys):
    assert main(['--height', '1.75']) == 0
    generated = capsys.readouterr().out
    assert generated == skeleton_urdf(SKELETON)
    assert COMMITTED.read_text() == generated, (
        'config/urdf/human.urdf is stale: regenerate it with '
        'python -m stereo_mocap.core.body.urdf --height 1.75 > config/urdf/human.urdf')


def test_module_runs_as_a_command():
    result = subprocess.run([sys.executable, '-m', 'stereo_mocap.core.body.urdf', '--height',
                             '1.6'], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout == skeleton_urdf(Skeleton.from_height(1.6))


def test_offsets_file_gives_the_same_urdf(tmp_path):
    skeleton = Skeleton.from_height(1.62)
    as_list = tmp_path / 'offsets.json'
    as_list.write_text(json.dumps(skeleton.offsets.tolist()))
    as_map = tmp_path / 'offsets.yaml'
    as_map.write_text(yaml.safe_dump({n: skeleton.offsets[i].tolist()
                                      for i, n in enumerate(JOINT_NAMES) if i > 0}))
    for path in (as_list, as_map):
        out = tmp_path / 'out.urdf'
        assert main(['--offsets', str(path), '-o', str(out)]) == 0
        assert out.read_text() == skeleton_urdf(skeleton)
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump({'pelvis': [0, 0, 0], 'elbow': [1, 2, 3]}))
    assert main(['--offsets', str(bad)]) == 2


def urdf_positions(manager, pose):
    """Each joint's link origin and frame in the world, from pytransform3d's kinematics."""
    for name, value in zip(DOF_NAMES, pose.dof_positions, strict=True):
        manager.set_joint(name, float(value))
    root = np.eye(4)
    root[:3, :3] = quaternion_to_matrix(pose.root_orientation)
    root[:3, 3] = pose.root_position
    transforms = np.stack([root @ manager.get_transform(n, 'pelvis') for n in JOINT_NAMES])
    return transforms[:, :3, 3], transforms[:, :3, :3]


LIMBS = (('r_shoulder', 'r_elbow', 'r_wrist'), ('l_shoulder', 'l_elbow', 'l_wrist'),
         ('r_hip', 'r_knee', 'r_ankle'), ('l_hip', 'l_knee', 'l_ankle'))


def limb_bends(points):
    """(4,) or (n, 4) angle between the two segments of each limb, rad."""
    out = []
    for upper, hinge, end in LIMBS:
        u = points[..., JOINT_NAMES.index(hinge), :] - points[..., JOINT_NAMES.index(upper), :]
        v = points[..., JOINT_NAMES.index(end), :] - points[..., JOINT_NAMES.index(hinge), :]
        out.append(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, -1)))
    return np.stack(out, axis=-1)


def exact_joints(points):
    """(16,) bool: False for the end of a limb whose twist is held (nearly straight)."""
    exact = np.ones(NUM_JOINTS, dtype=bool)
    for (_, _, end), bend in zip(LIMBS, limb_bends(points), strict=True):
        exact[JOINT_NAMES.index(end)] = bend > DEFAULT_TWIST_MIN_BEND_RAD + 1e-3
    return exact


def position_tolerance(points):
    """(16,) metres: 1e-6, plus 2 |v| sin(bend / 2) at the end of a nearly straight limb."""
    tolerance = np.full(NUM_JOINTS, POSITION_TOL_M)
    for (_, hinge, end), bend in zip(LIMBS, limb_bends(points), strict=True):
        if bend <= DEFAULT_TWIST_MIN_BEND_RAD + 1e-3:
            lower = np.linalg.norm(points[JOINT_NAMES.index(end)]
                                   - points[JOINT_NAMES.index(hinge)])
            tolerance[JOINT_NAMES.index(end)] += 2.0 * lower * math.sin(bend / 2.0)
    return tolerance


def random_points(rng, n):
    """n frames of FK of random rotations at every joint, with every limb visibly bent."""
    rotations = Rotation.random(4 * n * NUM_JOINTS, random_state=rng).as_matrix()
    rotations = rotations.reshape(4 * n, NUM_JOINTS, 3, 3)
    points = SKELETON.forward_kinematics(rng.uniform(-1.0, 1.0, (4 * n, 3)), rotations)[0]
    # A nearly straight limb keeps its twist, so its end is only close, not exact.
    bent = np.all(limb_bends(points) > DEFAULT_TWIST_MIN_BEND_RAD + 0.02, axis=1)
    assert bent.sum() >= n
    return points[bent][:n]


@pytest.mark.parametrize('source', ['random', *sorted(MOTIONS)])
def test_pytransform3d_kinematics_reproduce_the_points(source):
    manager = UrdfTransformManager()
    manager.load_urdf(skeleton_urdf(SKELETON))
    if source == 'random':
        points = random_points(np.random.default_rng(3), 12)
    else:
        clip = make_motion(source, SKELETON, fps=30.0, duration_s=4.0, seed=5)
        points = clip.joint_positions[::10]
    solver = JointAngleSolver(SKELETON)
    worst_position = worst_rotation = 0.0
    for frame in points:
        pose = solver.solve(frame, TRACKED)
        positions, rotations = urdf_positions(manager, pose)
        # The solver's own recomposition, for the link orientations.
        _, global_rotations = SKELETON.forward_kinematics(pose.root_position,
                                                          pose.local_rotations)
        errors = np.linalg.norm(positions - frame, axis=1)
        assert np.all(errors < position_tolerance(frame)), errors
        worst_position = max(worst_position, np.max(errors[exact_joints(frame)]))
        worst_rotation = max(worst_rotation, np.abs(rotations - global_rotations).max())
    assert worst_position < POSITION_TOL_M, worst_position
    assert worst_rotation < 1e-9, worst_rotation
