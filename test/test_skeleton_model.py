"""The skeleton tracker's parts: kinematics, fit, assignment, occlusion, hypotheses, person."""

import numpy as np
import pytest

from stereo_mocap.core.body.capsules import hidden_by_body, segment_radii
from stereo_mocap.core.body.joint_angles import DOF_INDEX, DOF_NAMES, dofs_to_local_rotations
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, PARENTS, Skeleton
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
from stereo_mocap.core.skeleton.assignment import (
    AssignmentConfig,
    assign_view,
    symmetric_epipolar_distance,
)
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import BodyPose, FitConfig, fit_pose
from stereo_mocap.core.skeleton.hypotheses import (
    HypothesesConfig,
    LimbSwapMonitor,
    exchanged_joints,
    swap_labels,
)
from stereo_mocap.core.skeleton.kinematics import (
    BodyKinematics,
    rotation_from_vector,
    rotation_vector,
)
from stereo_mocap.core.skeleton.motion import MotionModel, default_joint_limits
from stereo_mocap.core.skeleton.offsets import MarkerOffsets, OffsetConfig
from stereo_mocap.core.skeleton.person import PersonModel, trimmed_mean
from stereo_mocap.core.skeleton.reacquire import BlobPoints, ReacquireConfig, reacquire_limbs
from stereo_mocap.core.skeleton.search import SearchConfig, search_pose
from stereo_mocap.core.skeleton.uncertainty import joint_sigmas_m
from stereo_mocap.core.skeleton.visibility import JointVisibility
from stereo_mocap.core.states import TrackState

J = JOINT_INDEX
SKELETON = Skeleton.from_height(1.75)
RNG = np.random.default_rng(7)


def _pose(scale=0.4, seed=0) -> BodyPose:
    rng = np.random.default_rng(seed)
    dofs = np.clip(rng.normal(0.0, scale, 21), default_joint_limits()[:, 0],
                   default_joint_limits()[:, 1])
    return BodyPose(np.array([0.1, -0.2, 0.95]), rotation_from_vector(rng.normal(0, 0.3, 3)),
                    dofs)


def _views() -> CameraViews:
    """The synthetic rig 3 m in front of a person at the origin (left optical frame pose)."""
    scene = SyntheticStereoScene(SceneConfig(duration_s=0.1))
    return CameraViews.from_stereo(scene.rig, (scene.world_from_left, scene.left_position))


def test_forward_kinematics_is_the_skeletons():
    pose = _pose()
    positions, frames = BodyKinematics(SKELETON).forward(pose.root_position, pose.root_rotation,
                                                         pose.dofs)
    local = dofs_to_local_rotations(pose.dofs)
    local[0] = pose.root_rotation
    expected, expected_frames = SKELETON.forward_kinematics(pose.root_position, local)
    np.testing.assert_allclose(positions, expected, atol=1e-12)
    np.testing.assert_allclose(frames, expected_frames, atol=1e-12)


def test_jacobian_matches_finite_differences():
    kinematics = BodyKinematics(SKELETON)
    pose = _pose(seed=3)
    positions, _, jac = kinematics.forward(pose.root_position, pose.root_rotation, pose.dofs,
                                           jacobian=True)
    eps = 1e-7
    for k in range(27):
        step = np.zeros(27)
        step[k] = eps
        moved = pose.moved(step)
        shifted, _ = kinematics.forward(moved.root_position, moved.root_rotation, moved.dofs)
        np.testing.assert_allclose((shifted - positions) / eps, jac[:, :, k], atol=2e-6)


@pytest.mark.parametrize('angle', [0.0, 1e-8, 0.7, np.pi - 1e-7, np.pi])
def test_rotation_vector_round_trip(angle):
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    rotation = rotation_from_vector(axis * angle)
    np.testing.assert_allclose(rotation_from_vector(rotation_vector(rotation)), rotation,
                               atol=1e-6)


def test_fit_recovers_a_pose_from_two_views_and_respects_the_limits():
    kinematics = BodyKinematics(SKELETON)
    views = _views()
    truth = _pose(seed=5)
    joints, _ = kinematics.forward(truth.root_position, truth.root_rotation, truth.dofs)
    pixels, _ = views.project(joints)
    measured = pixels + RNG.normal(0.0, 0.2, pixels.shape)
    weights = np.ones((2, NUM_JOINTS))
    weights[1, J['r_wrist']] = 0.0        # a wrist seen by the left camera only
    start = BodyPose(truth.root_position + [0.03, -0.02, 0.02],
                     rotation_from_vector([0.05, 0.0, -0.05]) @ truth.root_rotation,
                     truth.dofs + RNG.normal(0.0, 0.08, 21))
    limits = default_joint_limits()
    sigma = MotionModel().prior_sigma(1.0 / 30.0)
    fit = fit_pose(kinematics, views, measured, weights, start, start, sigma, limits,
                   FitConfig())
    error_mm = 1000.0 * np.linalg.norm(fit.positions - joints, axis=1)
    # 0.2 px of noise is ~12 mm of depth per joint at 3 m: the body fit averages it down.
    assert np.median(error_mm) < 6.0 and error_mm.max() < 40.0
    assert np.all(fit.pose.dofs >= limits[:, 0] - 1e-12)
    assert np.all(fit.pose.dofs <= limits[:, 1] + 1e-12)
    assert np.isnan(fit.residuals_px[1, J['r_wrist']])
    assert np.nanmax(fit.residuals_px) < 1.5


def test_fit_shrugs_off_a_wrong_marker():
    kinematics = BodyKinematics(SKELETON)
    views = _views()
    truth = _pose(seed=9)
    joints, _ = kinematics.forward(truth.root_position, truth.root_rotation, truth.dofs)
    pixels, _ = views.project(joints)
    measured = pixels.copy()
    measured[0, J['l_wrist']] += [25.0, -15.0]    # another blob, in one view
    fit = fit_pose(kinematics, views, measured, np.ones((2, NUM_JOINTS)), truth, truth,
                   MotionModel().prior_sigma(1.0 / 30.0), default_joint_limits(), FitConfig())
    error_mm = 1000.0 * np.linalg.norm(fit.positions - joints, axis=1)
    assert error_mm.max() < 20.0
    assert fit.residuals_px[0, J['l_wrist']] > 15.0     # left as an outlier, not absorbed


def test_assignment_takes_near_blobs_and_leaves_hidden_joints_empty():
    config = AssignmentConfig()
    predicted = np.full((NUM_JOINTS, 2), np.nan)
    predicted[0] = [100.0, 100.0]
    predicted[1] = [200.0, 100.0]
    predicted[2] = [300.0, 100.0]
    candidates = np.array([[103.0, 100.0], [240.0, 100.0], [301.0, 102.0]])
    gates = np.full(NUM_JOINTS, 10.0)
    usable = np.ones(NUM_JOINTS, dtype=bool)
    none = np.full(3, -1)
    visible = np.zeros(NUM_JOINTS, dtype=bool)
    result = assign_view(predicted, gates, candidates, none, usable, visible, config)
    assert result.candidate[0] == 0 and result.candidate[2] == 2
    assert result.candidate[1] == -1                  # 40 px away: outside its gate
    # The blob LK followed as joint 1 is accepted well outside the gate.
    lk = np.array([-1, 1, -1])
    result = assign_view(predicted, gates, candidates, lk, usable, visible, config)
    assert result.candidate[1] == 1
    # A joint predicted hidden by the body does not take a blob half a gate away.
    occluded = visible.copy()
    occluded[0] = True
    candidates[0] = [105.0, 100.0]
    result = assign_view(predicted, gates, candidates, none, usable, occluded, config)
    assert result.candidate[0] == -1


def test_symmetric_epipolar_distance_on_a_parallel_rig():
    rig = StereoRig.parallel(640, 480, 500.0, 0.3)
    left = np.array([[300.0, 200.0], [300.0, 200.0]])
    right = np.array([[250.0, 200.0], [250.0, 203.0]])
    np.testing.assert_allclose(symmetric_epipolar_distance(rig.fundamental_matrix, left, right),
                               [0.0, 3.0], atol=1e-9)


def _standing_points(skeleton: Skeleton = SKELETON) -> np.ndarray:
    pose = BodyPose(np.array([0.0, 0.0, skeleton.pelvis_height]), np.eye(3), np.zeros(21))
    dofs = pose.dofs.copy()
    dofs[DOF_INDEX['r_shoulder_x']] = 1.2       # arms down-ish, elbows bent
    dofs[DOF_INDEX['l_shoulder_x']] = -1.2
    dofs[DOF_INDEX['r_elbow_z']] = 0.9
    dofs[DOF_INDEX['l_elbow_z']] = -0.9
    dofs[DOF_INDEX['r_knee_y']] = 0.4
    positions, _ = BodyKinematics(skeleton).forward(pose.root_position, np.eye(3), dofs)
    return positions


def _decision(right: np.ndarray, wrong: np.ndarray, lengths: np.ndarray, frames: int,
              noise_m: float) -> tuple[list[str], int]:
    """A monitor fed ``frames`` noisy frames of the right labels (asserting no exchange),
    then the wrong labels until it decides: what it exchanged, and after how many frames."""
    monitor = LimbSwapMonitor()
    for _ in range(frames):
        noisy = right + RNG.normal(0.0, noise_m, right.shape)
        assert monitor.update(noisy, noisy, lengths) == []
    decided, frames_needed = [], 0
    while not decided and frames_needed < 10:
        noisy = wrong + RNG.normal(0.0, noise_m, right.shape)
        decided = monitor.update(noisy, noisy, lengths)
        frames_needed += 1
    return decided, frames_needed


def test_swapped_legs_are_detected_over_frames_and_correct_labels_are_kept():
    points = _standing_points()
    swapped = points.copy()
    swapped[[J['r_knee'], J['r_ankle'], J['l_knee'], J['l_ankle']]] = points[
        [J['l_knee'], J['l_ankle'], J['r_knee'], J['r_ankle']]]
    decided, frames_needed = _decision(points, swapped, SKELETON.bone_lengths, 30, 0.005)
    assert decided == ['legs'] and 2 <= frames_needed <= 7
    assigned = np.arange(32).reshape(2, 16)
    swap_labels(assigned, 'legs')
    assert assigned[0, J['r_knee']] == J['l_knee'] and assigned[1, J['l_ankle']] == 16 + J[
        'r_ankle']


def test_crossed_ankles_alone_are_swapped_and_the_knees_kept():
    # Feet apart, knees right, only the ankles' labels crossed (CMU 01_01 after a jump):
    # the shanks measure too long, the crossed ones right.
    points = _standing_points()
    points[J['l_ankle']] += [0.0, 0.15, 0.0]
    points[J['r_ankle']] += [0.0, -0.15, 0.0]
    crossed = points.copy()
    crossed[[J['r_ankle'], J['l_ankle']]] = points[[J['l_ankle'], J['r_ankle']]]
    lengths = np.linalg.norm(points - points[np.maximum(PARENTS, 0)], axis=1)
    monitor = LimbSwapMonitor()
    for _ in range(20):
        assert monitor.update(points, points, lengths) == []
    decided = []
    for _ in range(10):
        decided = monitor.update(crossed, crossed, lengths)
        if decided:
            break
    assert decided == ['ankles']
    assigned = np.arange(32).reshape(2, 16)
    swap_labels(assigned, 'ankles')
    assert assigned[0, J['r_ankle']] == J['l_ankle'] and assigned[0, J['r_knee']] == J['r_knee']


def _arm_reaching(reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Standing joints with the right wrist ``reach_m`` from the shoulder, and the lengths."""
    points = _standing_points()
    shoulder, elbow, wrist = J['r_shoulder'], J['r_elbow'], J['r_wrist']
    lengths = np.linalg.norm(points - points[np.maximum(PARENTS, 0)], axis=1)
    upper, fore = lengths[elbow], lengths[wrist]
    to_shoulder = (points[shoulder] - points[elbow]) / upper
    across = np.cross(to_shoulder, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    cos = (upper ** 2 + fore ** 2 - reach_m ** 2) / (2 * upper * fore)
    points[wrist] = points[elbow] + fore * (cos * to_shoulder + np.sqrt(1 - cos ** 2) * across)
    return points, lengths


def test_a_folded_arm_is_unfolded_over_frames_and_a_straight_one_kept():
    # The elbow on its wrist's marker and the wrist on the elbow's (CMU 131_01): the forearm
    # keeps its length, only the upper arm's root bone tells, in 3D (here 5 cm off).
    elbow, wrist = J['r_elbow'], J['r_wrist']
    points, lengths = _arm_reaching(SKELETON.bone_lengths[elbow] + 0.05)
    folded = points.copy()
    folded[[elbow, wrist]] = points[[wrist, elbow]]
    # 3 mm: the triangulation noise of correctly labelled markers, 50 frames without a fold.
    decided, frames_needed = _decision(points, folded, lengths, 50, 0.003)
    assert decided == ['right arm'] and frames_needed <= 5
    assigned = np.arange(32).reshape(2, 16)
    swap_labels(assigned, 'right arm')
    assert assigned[0, elbow] == wrist and assigned[1, wrist] == 16 + elbow
    assert exchanged_joints('right arm') == [elbow, wrist]


def test_an_arm_bent_so_a_fold_fits_as_well_is_not_folded_by_noise():
    # With the wrist as far from the shoulder as the upper arm is long, the folded labels fit
    # the bones exactly as well as the right ones (CMU 01_01 holds such a bend for 10
    # frames): only noise tells them apart, and noise must not fold a correct arm. Correctly
    # labelled markers' bone lengths spread 8 mm (p99) on the realistic scenes, about 2 mm of
    # noise per coordinate; 3 mm is half as much again.
    points, lengths = _arm_reaching(SKELETON.bone_lengths[J['r_elbow']])
    for noise_m in (0.002, 0.003):
        monitor = LimbSwapMonitor()
        for _ in range(2000):
            noisy = points + RNG.normal(0.0, noise_m, points.shape)
            assert 'right arm' not in monitor.update(noisy, noisy, lengths)


def test_a_limb_wrong_in_another_way_is_not_taken_for_a_fold():
    # The elbow on a marker 10 cm off its bone, the wrist 5 cm too far for a fold: the
    # folded labels beat the own (5 against 10 cm) but do not fit the upper arm either, so
    # they are no evidence for a fold.
    shoulder, elbow = J['r_shoulder'], J['r_elbow']
    points, lengths = _arm_reaching(SKELETON.bone_lengths[elbow] + 0.05)
    wrong = points.copy()
    wrong[elbow] = points[shoulder] + (points[elbow] - points[shoulder]) * (
        (lengths[elbow] + 0.10) / lengths[elbow])
    monitor = LimbSwapMonitor()
    for _ in range(30):
        assert 'right arm' not in monitor.update(wrong, wrong, lengths)
    loose = LimbSwapMonitor(HypothesesConfig(fold_gate_m=0.1))   # without the gate: a fold
    assert any('right arm' in loose.update(wrong, wrong, lengths) for _ in range(10))


def test_reacquire_unfolds_an_arm_with_elbow_and_wrist_exchanged():
    points = _standing_points()
    elbow, wrist = J['r_elbow'], J['r_wrist']
    labelled = BlobPoints(points[[wrist, elbow]], np.array([10, 11]), np.array([20, 21]))
    current = {elbow: 0, wrist: 1}        # the elbow holds the wrist's marker and vice versa
    free = BlobPoints(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0, int))
    changes = reacquire_limbs(points, current, labelled, free, SKELETON.bone_lengths,
                              ReacquireConfig())
    assert changes == {elbow: 1, wrist: 0}


def test_reacquire_takes_free_points_at_the_bone_lengths():
    points = _standing_points()
    knee, ankle = J['l_knee'], J['l_ankle']
    decoy = points[J['r_ankle']] + [0.3, 0.0, 0.0]
    free = BlobPoints(np.array([decoy, points[ankle], points[knee]]), np.array([5, 6, 7]),
                      np.array([8, 9, 10]))
    # The other limbs have their two-view markers; the left leg has lost both.
    others = [J[n] for n in ('r_elbow', 'r_wrist', 'l_elbow', 'l_wrist', 'r_knee', 'r_ankle')]
    labelled = BlobPoints(points[others], np.arange(len(others)), np.arange(len(others)))
    current = {joint: row for row, joint in enumerate(others)}
    predicted = points.copy()
    predicted[[knee, ankle]] += [0.0, 0.1, 0.1]    # the leg's prediction 14 cm off
    changes = reacquire_limbs(predicted, current, labelled, free, SKELETON.bone_lengths,
                              ReacquireConfig())
    offset = len(others)
    assert changes == {knee: offset + 2, ankle: offset + 1}


def test_person_model_trimmed_calibration_is_held():
    assert trimmed_mean(np.array([[1.0], [1.1], [0.9], [10.0], [1.0]]), 0.2)[0] == \
        pytest.approx(1.0333, abs=1e-3)
    true = Skeleton.from_height(1.6)
    person = PersonModel(SKELETON)
    points = _standing_points(true)
    _, frames = BodyKinematics(true).forward(points[0], np.eye(3), np.zeros(21))
    measured = np.ones(NUM_JOINTS, dtype=bool)
    for frame in range(person.config.frames):
        noisy = points + RNG.normal(0.0, 0.003, points.shape)
        if frame == 3:
            noisy[J['l_knee']] += 0.3                  # one mislabelled frame
        person.add_frame(noisy, measured, frames)
    assert person.calibrated
    np.testing.assert_allclose(person.skeleton.bone_lengths, true.bone_lengths, atol=0.006)
    held = person.skeleton
    person.add_frame(points * 2.0, measured, frames)
    assert person.skeleton is held


def test_person_model_takes_a_high_pelvis_and_refuses_a_torso_marker_on_another_joint():
    # The CMU run's pelvis joint sits 19 cm above its hip joints (the default: 5 cm).
    offsets = np.array(SKELETON.offsets)
    for hip in (J['r_hip'], J['l_hip']):
        offsets[hip, 2] = -0.19
    true = Skeleton(offsets=offsets, pelvis_height=SKELETON.pelvis_height + 0.14)
    points = _standing_points(true)
    _, frames = BodyKinematics(true).forward(points[0], np.eye(3), np.zeros(21))
    wrong = points.copy()
    wrong[J['r_shoulder']] = points[J['r_elbow']]      # a shoulder labelled on its elbow
    person = PersonModel(SKELETON)
    person.add_frame(wrong, np.ones(NUM_JOINTS, dtype=bool), frames)
    np.testing.assert_allclose(person.skeleton.offsets[J['r_hip']], offsets[J['r_hip']],
                               atol=1e-9)
    np.testing.assert_array_equal(person.skeleton.offsets[J['r_shoulder']],
                                  SKELETON.offsets[J['r_shoulder']])


def test_capsules_predict_the_renderers_occlusion():
    scene = SyntheticStereoScene(SceneConfig(motion='turn', duration_s=6.0))
    radii = segment_radii(scene.skeleton)
    centre = scene.left_position
    predicted_hidden = truly_hidden = both = false_alarm = 0
    for index in range(0, scene.num_frames, 6):
        frame = scene.frame(index)
        hidden = hidden_by_body(centre, frame.truth.joints_world, radii)
        truth = frame.truth.visible_fraction_left < 0.5
        predicted_hidden += hidden.sum()
        truly_hidden += truth.sum()
        both += (hidden & truth).sum()
        false_alarm += (hidden & (frame.truth.visible_fraction_left > 0.99)).sum()
    assert truly_hidden > 20
    assert both >= 0.6 * truly_hidden
    assert false_alarm <= 0.05 * predicted_hidden


def test_marker_offsets_follow_the_segment_and_fill_unmeasured_joints():
    # The person's left wrist marker sits 8 cm off the model's, along the forearm's parent
    # (elbow) frame's x axis; the model's head is 5 cm off its neck marker's subtree.
    skeleton = SKELETON
    kinematics = BodyKinematics(skeleton)
    dofs = np.zeros(len(DOF_NAMES))
    model, frames = kinematics.forward(np.zeros(3), np.eye(3), dofs)
    offset_world = np.zeros((NUM_JOINTS, 3))
    wrist, neck, head = J['l_wrist'], J['neck'], J['head']
    offset_world[wrist] = frames[J['l_elbow']] @ [0.08, 0.0, 0.0]
    offset_world[neck] = [0.0, 0.05, 0.0]
    every = np.ones(NUM_JOINTS, dtype=bool)
    every[head] = False                       # the head is never measured
    offsets = MarkerOffsets(OffsetConfig(smoothing=1.0))
    offsets.place(model, frames, model + offset_world, every)
    # Turn the whole body 90 deg about z; now the wrist is hidden too.
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    model2, frames2 = kinematics.forward(np.zeros(3), turn, dofs)
    seen = every.copy()
    seen[wrist] = False
    measured = model2 + offset_world @ turn.T
    placed = offsets.place(model2, frames2, measured, seen)
    np.testing.assert_allclose(placed[wrist], model2[wrist] + turn @ offset_world[wrist],
                               atol=1e-12)
    np.testing.assert_allclose(placed[head], model2[head] + turn @ offset_world[neck],
                               atol=1e-12)
    np.testing.assert_array_equal(placed[seen], measured[seen])
    offsets.reset()
    assert not offsets.known.any()


def test_camera_views_triangulate_and_move_points_onto_rays():
    views = _views()
    points = np.array([[0.3, -0.2, 1.1], [-0.4, 0.5, 0.2]])
    pixels, _ = views.project(points)
    np.testing.assert_allclose(views.triangulate(pixels[0], pixels[1]), points, atol=1e-9)
    # A point 10 cm off in depth and 2 cm sideways ends up where the pixel says.
    moved = views.onto_rays(1, pixels[1], points + [[0.1, 0.02, 0.0], [-0.1, 0.0, 0.02]])
    np.testing.assert_allclose(views.project(moved)[0][1], pixels[1], atol=1e-9)
    assert views.triangulate(np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 3)


def test_search_finds_a_body_turned_while_unseen():
    # A person with bent knees and elbows (no front/back mirror explains them) turned by
    # 40 deg and moved 30 cm since the last pose: the best heading is the nearest step.
    # (Side-on to the rig, 100 deg, no heading explains every marker in one frame: the
    # limbs overlap in the images. The tracker's rivals settle that over frames.)
    views = _views()
    kinematics = BodyKinematics(SKELETON)
    limits = default_joint_limits()
    dofs = np.zeros(len(DOF_NAMES))
    for name, angle in (('r_knee_y', 0.6), ('l_knee_y', 0.3), ('r_elbow_z', 0.8),
                        ('l_elbow_z', -0.7), ('r_hip_y', -0.4)):
        dofs[DOF_INDEX[name]] = angle
    last = BodyPose(np.array([0.0, 0.0, 0.95]), np.eye(3), dofs)
    turn = rotation_from_vector(np.array([0.0, 0.0, np.radians(40.0)]))
    truth = BodyPose(np.array([0.3, 0.1, 0.95]), turn, dofs)
    positions, _ = kinematics.forward(truth.root_position, truth.root_rotation, truth.dofs)
    pixels, _ = views.project(positions)
    candidates = [pixels[v][np.all(np.isfinite(pixels[v]), axis=1)] for v in range(2)]
    lk = [np.full(len(c), -1, dtype=np.intp) for c in candidates]
    found = search_pose(kinematics, views, candidates, lk, positions, last, limits,
                        FitConfig(), AssignmentConfig(), SearchConfig())
    assert found and found[0].explained == 32               # every marker in both views
    assert np.degrees(found[0].yaw_rad) == pytest.approx(45.0)
    fitted, _ = kinematics.forward(found[0].fit.pose.root_position,
                                   found[0].fit.pose.root_rotation, found[0].fit.pose.dofs)
    assert np.max(np.linalg.norm(fitted - positions, axis=1)) < 0.01


def test_joint_sigmas_grow_as_the_views_fix_a_joint_less():
    # A standing pose 3 m from the rig, the prior as wide as the tracker's.
    kinematics = BodyKinematics(SKELETON)
    views = _views()
    pose = _pose(scale=0.2, seed=3)
    sigma = MotionModel().prior_sigma(1.0 / 30.0)
    every = np.ones((2, NUM_JOINTS), dtype=bool)
    knee, ankle = J['r_knee'], J['r_ankle']

    positions, _ = kinematics.forward(pose.root_position, pose.root_rotation, pose.dofs)
    pixels, _ = views.project(positions)

    def sigmas(used):
        # The fit of exact markers stays at the pose; its Jacobians give the deviations.
        fit = fit_pose(kinematics, views, np.where(used[..., None], pixels, np.nan),
                       used.astype(float), pose, pose, sigma, default_joint_limits(),
                       FitConfig())
        return joint_sigmas_m(fit, 1.0, sigma)

    everywhere = sigmas(every)
    assert np.all(everywhere < 0.06)
    # The knee in the left view only: its hip and ankle are triangulated, so its ray meets
    # the circle the thigh and shank allow.
    knee_one_view = every.copy()
    knee_one_view[1, knee] = False
    assert sigmas(knee_one_view)[knee] < 2.0 * everywhere[knee]
    # The ankle in no view: held by the prior alone.
    unseen = every.copy()
    unseen[:, ankle] = False
    assert sigmas(unseen)[ankle] > 3.0 * everywhere[ankle]
    # Knee and ankle in one view each sit on their rays at the bone lengths from the hip:
    # fixed, though less well than with both views.
    leg_one_view = knee_one_view.copy()
    leg_one_view[1, ankle] = False
    assert everywhere[ankle] < sigmas(leg_one_view)[ankle] < sigmas(unseen)[ankle]


def test_an_estimate_the_frame_does_not_fix_is_lost_and_a_fixed_one_predicted():
    visibility = JointVisibility(predicted_timeout_s=1.0, unexplained_timeout_s=0.0,
                                 max_sigma_m=0.03)
    seen = np.ones((2, NUM_JOINTS), dtype=bool)
    seen[1, [J['r_knee'], J['l_knee']]] = False          # both knees in one view only
    sigma = np.full(NUM_JOINTS, 0.01)
    sigma[J['l_knee']] = 0.2
    states = visibility.states(0.0, seen, np.ones(NUM_JOINTS, dtype=bool), sigma)
    assert states[J['r_knee']] == TrackState.PREDICTED
    assert states[J['l_knee']] == TrackState.LOST
    # A joint measured in both views is TRACKED whatever the fit's model says of it.
    sigma[J['pelvis']] = 0.5
    states = visibility.states(0.1, seen, np.ones(NUM_JOINTS, dtype=bool), sigma)
    assert states[J['pelvis']] == TrackState.TRACKED
