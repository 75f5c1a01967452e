"""The world frame: derived from the person's A-pose (core/skeleton/world.py, the tracker) and
found from a board on the floor (core/calibration/world.py, ``calibrate --world``)."""

import numpy as np
import pytest

from stereo_mocap.cli import calibrate
from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.calibration.board import Board
from stereo_mocap.core.calibration.synthetic import floor_board_pose, render_stereo_views
from stereo_mocap.core.calibration.world import world_from_floor_board
from stereo_mocap.core.errors import CalibrationError, StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import write_stereo_calibration
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.world_pose_yaml import read_world_pose, write_world_pose
from stereo_mocap.core.pipeline import StereoPipeline
from stereo_mocap.core.scene.session import a_pose_rotations
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene, rig_pose_in_world
from stereo_mocap.core.skeleton.world import body_axis_world, world_from_standing
from stereo_mocap.ros.graph import SYNTHETIC_WORLD_FILE, node_command, stereo_graph

# Tolerances of a recovered rig pose (the brief's: 1 cm, 0.5 deg).
POSITION_TOLERANCE_M = 0.01
ANGLE_TOLERANCE_DEG = 0.5


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation between two rotation matrices, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


def _tilted_rig_pose(pitch_deg: float, roll_deg: float, height_m: float):
    """The synthetic rig 3 m in front of the origin, pitched down and rolled."""
    rotation = (rig_pose_in_world(3.0, height_m, 0.3)[0]
                @ axis_rotation('x', -np.radians(pitch_deg)) @ axis_rotation('z',
                                                                            np.radians(roll_deg)))
    return rotation, np.array([3.0, -0.15, height_m])


def test_world_from_standing_recovers_the_rig_from_an_exact_a_pose():
    scene = SyntheticStereoScene(SceneConfig(motion='arm_wave', duration_s=0.1,
                                             calibration_hold_s=0.1))
    rotation, position = _tilted_rig_pose(20.0, -5.0, 1.9)
    # The A-pose on the floor at the origin facing +x, as the scene's calibration start has it.
    joints, _ = scene.skeleton.forward_kinematics(
        np.array([0.0, 0.0, scene.skeleton.pelvis_height]), a_pose_rotations(0.0))
    left = (joints - position) @ rotation
    derived_rotation, derived_position = world_from_standing(left, scene.skeleton)
    assert _angle_deg(derived_rotation, rotation) < 1e-6
    assert np.allclose(derived_position, position, atol=1e-9)


def test_world_from_standing_names_the_missing_joints():
    joints = np.full((16, 3), np.nan)
    with pytest.raises(StereoMocapError, match='head, l_ankle, r_ankle, l_hip, r_hip, pelvis'):
        world_from_standing(joints, SyntheticStereoScene(SceneConfig(duration_s=0.1)).skeleton)


def test_the_body_axis_is_up_whatever_the_camera_pitch():
    scene = SyntheticStereoScene(SceneConfig(motion='arm_wave', duration_s=0.1))
    joints, _ = scene.skeleton.forward_kinematics(
        np.array([0.0, 0.0, scene.skeleton.pelvis_height]), a_pose_rotations(0.7))
    for pitch in (0.0, 30.0):
        rotation, position = _tilted_rig_pose(pitch, 8.0, 1.5)
        provisional, _ = body_axis_world((joints - position) @ rotation)
        # Clipped: two unit vectors a rounding apart can have a dot product just above 1.
        up_error = np.degrees(np.arccos(np.clip(provisional[2] @ rotation[2], -1.0, 1.0)))
        assert up_error < 3.0, (pitch, up_error)


def test_the_tracker_derives_the_rig_pose_from_a_rendered_a_pose():
    """No world pose given: StereoPipeline (as the triangulator) derives the scene's rig.

    The rig pitched down 14 deg and rolled 4 deg, 1.6 m up: the first labelling works in the
    blobs' body-axis frame, not the image's vertical.
    """
    scene = SyntheticStereoScene(SceneConfig(motion='arm_wave', duration_s=0.1,
                                             calibration_hold_s=1.0))
    # The rig re-posed: the renderer follows world_from_left.
    scene.world_from_left, scene.left_position = _tilted_rig_pose(14.0, 4.0, 1.6)
    pipeline = StereoPipeline(scene.rig, None)
    tracker = pipeline.reconstructor
    errors = []
    for frame in scene:
        out = pipeline.process(frame.truth.stamp_s, frame.left_image, frame.right_image)
        if tracker.derived_world.settled:
            errors.append(np.nanmean(np.linalg.norm(
                out.reconstruction.points_world - frame.truth.joints_world, axis=1)))
            if len(errors) == 5:
                break
    derived = tracker.derived_world
    assert derived.settled and derived.frames >= 20 and derived.problem is None
    rotation, position = tracker.world_from_left
    assert _angle_deg(rotation, scene.world_from_left) < ANGLE_TOLERANCE_DEG
    assert np.linalg.norm(position - scene.left_position) < POSITION_TOLERANCE_M
    assert np.mean(errors) < 0.01       # the joints in the true world frame, metres
    assert 'derived from the person\'s start pose' in derived.describe()


@pytest.mark.parametrize('case', ['synthetic rig', 'pitched rig'])
def test_a_floor_board_gives_the_rig_pose(case):
    rig = StereoRig.converged(640, 480, 500.0, 0.3, 0.0)
    if case == 'synthetic rig':   # level cameras 1.1 m up: the board seen at 20 deg
        world, board = rig_pose_in_world(3.0, 1.1, 0.3), Board('chessboard', 5, 8, 0.2)
    else:
        world, board = _tilted_rig_pose(30.0, 3.0, 1.8), Board('chessboard', 9, 6, 0.08)
    views = render_stereo_views(rig, board, [floor_board_pose(board, world)])
    found = world_from_floor_board([('pair', *views[0])], board, rig)
    rotation, position = found.world_from_left
    assert _angle_deg(rotation, world[0]) < ANGLE_TOLERANCE_DEG
    assert np.linalg.norm(position - world[1]) < POSITION_TOLERANCE_M
    assert found.used_pairs == 1 and found.reprojection_rms_px < 0.5


def test_calibrate_world_writes_the_triangulators_params_file(tmp_path, capsys):
    rig = StereoRig.converged(640, 480, 500.0, 0.3, 0.0)
    world, board = _tilted_rig_pose(30.0, 3.0, 1.8), Board('chessboard', 9, 6, 0.08)
    write_stereo_calibration(rig, tmp_path / 'left.yaml', tmp_path / 'right.yaml')
    import cv2

    from stereo_mocap.ros.bag_io import BagWriter
    from stereo_mocap.ros.conversions import array_to_image
    for side in ('left', 'right'):
        (tmp_path / side).mkdir()
    with BagWriter(tmp_path / 'floor_bag') as bag:
        for side in ('left', 'right'):
            bag.add_topic(f'/stereo/{side}/image_raw', 'sensor_msgs/msg/Image')
        for k, pair in enumerate(render_stereo_views(
                rig, board, [floor_board_pose(board, world)] * 2)):
            for side, image in zip(('left', 'right'), pair, strict=True):
                cv2.imwrite(str(tmp_path / side / f'{k}.png'), image)
                stamp = (k + 1) * 100_000_000
                bag.write(f'/stereo/{side}/image_raw',
                          array_to_image(image, 'mono8', stamp, side), stamp)
    # The same two pairs as image folders and as a bag's image topics.
    for source in (['--left', str(tmp_path / 'left'), '--right', str(tmp_path / 'right')],
                   ['--bag', str(tmp_path / 'floor_bag')]):
        code = calibrate.main(['--world', *source, '--cols', '9', '--rows', '6', '--square',
                               '0.08', '--calibration', str(tmp_path)])
        out = capsys.readouterr().out
        assert code == 0, out
        assert 'in 2 of 2 pairs' in out and '1.80 m above the floor, 30.0 deg down' in out, out
        rotation, position = read_world_pose(tmp_path / calibrate.WORLD_FILE)
        assert _angle_deg(rotation, world[0]) < ANGLE_TOLERANCE_DEG
        assert np.linalg.norm(position - world[1]) < POSITION_TOLERANCE_M
        (tmp_path / calibrate.WORLD_FILE).unlink()
    # No calibration there: one message naming the file and how to make it, exit 2.
    code = calibrate.main(['--world', '--left', str(tmp_path / 'left'), '--right',
                           str(tmp_path / 'right'), '--cols', '9', '--rows', '6', '--square',
                           '0.08', '--calibration', str(tmp_path / 'left')])
    assert code == 2 and 'no left.yaml there' in capsys.readouterr().err


def test_world_pose_files_round_trip_and_refuse_what_is_not_one(tmp_path):
    pose = _tilted_rig_pose(12.0, 1.0, 1.4)
    read = read_world_pose(write_world_pose(tmp_path / 'w.yaml', pose, 'a\ncomment'))
    assert np.array_equal(read[0], pose[0]) and np.array_equal(read[1], pose[1])
    (tmp_path / 'bad.yaml').write_text('/**/triangulator:\n  ros__parameters: {}\n')
    with pytest.raises(CalibrationError, match='not a world pose params file'):
        read_world_pose(tmp_path / 'bad.yaml')


def test_only_the_synthetic_source_gets_the_synthetic_rigs_world():
    rotation, position = read_world_pose(SYNTHETIC_WORLD_FILE)
    expected = rig_pose_in_world(3.0, 1.1, 0.3)
    assert np.allclose(rotation, expected[0]) and np.allclose(position, expected[1])
    triangulator = {spec.label: spec for spec in stereo_graph()}['triangulator']
    assert str(SYNTHETIC_WORLD_FILE) in node_command(triangulator)
    for source in ('bag', 'video'):
        specs = {spec.label: spec for spec in stereo_graph({'source': source})}
        assert specs['triangulator'].params_files == ()
    given = {s.label: s for s in stereo_graph({'source': 'video'}, world_file='w.yaml')}
    assert node_command(given['triangulator'])[-2:] == ['--params-file', 'w.yaml']
