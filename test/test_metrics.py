import numpy as np
import pytest

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.body.skeleton import JOINT_INDEX
from stereo_mocap.core.metrics import (
    MIRROR_PAIRS,
    NON_LEAF_JOINTS,
    count_swaps,
    position_errors_mm,
    reacquisition_delays,
    rotation_angle_errors_deg,
    state_shares,
)
from stereo_mocap.core.states import TrackState

J = JOINT_INDEX


def test_position_errors_and_rotation_angles():
    truth = np.zeros((2, 16, 3))
    estimated = truth.copy()
    estimated[1, 3] = [0.003, 0.004, 0.0]
    errors = position_errors_mm(estimated, truth)
    assert errors[1, 3] == pytest.approx(5.0) and errors.sum() == pytest.approx(5.0)
    rotations = np.broadcast_to(np.eye(3), (1, 16, 3, 3)).copy()
    turned = rotations.copy()
    turned[0, 5] = axis_rotation('x', np.radians(30.0))
    angles = rotation_angle_errors_deg(turned, rotations)
    assert angles[0, 5] == pytest.approx(30.0) and angles.sum() == pytest.approx(30.0)


def test_mirror_pairs_and_non_leaf_joints():
    assert (J['l_wrist'], J['r_wrist']) in MIRROR_PAIRS and len(MIRROR_PAIRS) == 6
    assert J['head'] not in NON_LEAF_JOINTS and J['l_elbow'] in NON_LEAF_JOINTS


def test_swaps_count_each_run_once():
    truth = np.zeros((6, 16, 3))
    truth[:, J['l_wrist']] = [0.0, 0.3, 1.0]
    truth[:, J['r_wrist']] = [0.0, -0.3, 1.0]
    estimated = truth.copy()
    estimated[2:4, [J['l_wrist'], J['r_wrist']]] = truth[2:4, [J['r_wrist'], J['l_wrist']]]
    estimated[5, [J['l_wrist'], J['r_wrist']]] = truth[5, [J['r_wrist'], J['l_wrist']]]
    assert count_swaps(estimated, truth) == 2
    assert count_swaps(truth, truth) == 0


def test_reacquisition_delays_and_state_shares():
    visible = np.ones((8, 16), dtype=bool)
    visible[2:4, 0] = False                          # joint 0 reappears at frame 4
    states = np.full((8, 16), TrackState.TRACKED)
    states[2:6, 0] = TrackState.PREDICTED            # re-acquired at frame 6: delay 2
    assert reacquisition_delays(visible, states).tolist() == [2]
    shares = state_shares(states)
    assert shares.tracked == pytest.approx(100.0 * 124 / 128)
    assert shares.predicted == pytest.approx(100.0 * 4 / 128) and shares.lost == 0.0


def test_observable_rotation_errors_ignore_unobservable_twist():
    from stereo_mocap.core.body.skeleton import Skeleton
    from stereo_mocap.core.metrics import observable_rotation_errors_deg

    skeleton = Skeleton.from_height()
    truth = np.broadcast_to(np.eye(3), (2, 16, 3, 3)).copy()
    truth[1, J['l_elbow']] = axis_rotation('z', np.radians(-40.0))    # bent elbow in frame 1
    estimated = truth.copy()
    twist = axis_rotation('y', np.radians(25.0))                      # about the upper arm
    estimated[:, J['l_shoulder']] = estimated[:, J['l_shoulder']] @ twist
    estimated[:, J['neck']] = axis_rotation('z', np.radians(15.0))    # about the neck axis
    errors = observable_rotation_errors_deg(estimated, truth, skeleton)
    assert errors[0, J['l_shoulder']] == pytest.approx(0.0, abs=1e-6)   # straight: invisible
    assert errors[1, J['l_shoulder']] == pytest.approx(25.0)            # bent: counts
    assert errors[:, J['neck']] == pytest.approx([0.0, 0.0], abs=1e-6)
    swing = estimated.copy()
    swing[0, J['l_shoulder']] = axis_rotation('x', np.radians(30.0))    # raises the arm
    assert observable_rotation_errors_deg(swing, truth, skeleton)[0, J['l_shoulder']] \
        == pytest.approx(30.0)
