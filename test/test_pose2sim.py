"""The Pose2Sim demo readers (TOML calibration, OpenPose JSON, TRC) and the pair benchmark.

Real data: ../shared/data/real/pose2sim_demo (SOURCES.md section 1); the expected numbers
are SOURCES.md's own checks, and the bench's table (benchmarks/results/pose2sim.md).
"""

import json

import cv2
import numpy as np
import pytest

from stereo_mocap.cli import bench_pose2sim
from stereo_mocap.core.body.skeleton import JOINT_INDEX, JOINT_NAMES
from stereo_mocap.core.errors import CalibrationError, PoseDataError
from stereo_mocap.core.io.keypoints import KEYPOINT_OF_JOINT, UNOBSERVED_JOINTS, joint_columns
from stereo_mocap.core.io.openpose import (
    BODY_25B_NAMES,
    read_openpose_folder,
    read_openpose_frame,
    to_joints,
)
from stereo_mocap.core.io.pose2sim_calibration import read_pose2sim_calibration
from stereo_mocap.core.io.trc import (
    POSE2SIM_TRC_FRAME_OFFSET,
    WORLD_FROM_POSE2SIM_TRC,
    pose2sim_trc_joints,
    pose2sim_trc_to_world,
    read_trc,
)

TRC_NAME = 'S00_P00_T01_BalancingTrial_0-100.trc'
CAMERA_TABLE = """
[cam_01]
name = "cam_01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1681.2, 0.0, 533.0], [ 0.0, 1681.1, 948.1], [ 0.0, 0.0, 1.0]]
distortions = [ -0.0007, 0.0022, 1e-05, 1e-05]
rotation = [ 1.69, 1.05, -0.42]
translation = [ 0.32, 0.96, 2.89]
fisheye = false

[metadata]
adjusted = false
"""


@pytest.fixture(scope='module')
def demo_dir(shared_data):
    return shared_data / 'pose2sim_demo'


@pytest.fixture(scope='module')
def views(demo_dir):
    return read_pose2sim_calibration(demo_dir / 'Calib_qualisys.toml')


@pytest.fixture(scope='module')
def sequences(demo_dir):
    return [read_openpose_folder(demo_dir / 'pose-2d-openpose' / f'cam0{n}_json')
            for n in range(1, 5)]


@pytest.fixture(scope='module')
def trc(demo_dir):
    return read_trc(demo_dir / 'pose-3d' / TRC_NAME)


@pytest.fixture(scope='module')
def demo(demo_dir):
    return bench_pose2sim.load_demo(demo_dir)


# -- calibration -------------------------------------------------------------------------------

def test_calibration_cam_01_as_in_sources(views):
    assert [v.name for v in views] == ['cam_01', 'cam_02', 'cam_03', 'cam_04']
    cam = views[0].camera
    assert cam.size == (1088, 1920)                         # portrait: width 1088
    k = cam.camera_matrix
    np.testing.assert_allclose([k[0, 0], k[1, 1], k[0, 2], k[1, 2]],
                               [1681.2, 1681.1, 533.0, 948.1], atol=0.05)
    np.testing.assert_allclose(cam.distortion, [-0.000721609375, 0.002187234375, 9.5e-06,
                                                1.078125e-05, 0.0])
    rotation = cv2.Rodrigues(np.array([1.6882754799999993, 1.0483220499999997,
                                       -0.41955852000000016]))[0]
    np.testing.assert_allclose(views[0].rotation, rotation, atol=1e-15)
    np.testing.assert_allclose(views[0].translation, [0.3211048899999996, 0.9563320600000009,
                                                      2.8907130499999996])
    centres = [[1.46, -1.91, 1.90], [2.58, 0.71, 1.69], [-3.22, 2.23, 2.09], [-3.76, -1.42, 1.88]]
    np.testing.assert_allclose([v.centre for v in views], centres, atol=0.006)


def _write(tmp_path, text, name='calib.toml'):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_calibration_reads_a_minimal_file(tmp_path):
    (view,) = read_pose2sim_calibration(_write(tmp_path, CAMERA_TABLE))
    assert view.name == 'cam_01' and view.camera.distortion[4] == 0.0


@pytest.mark.parametrize('edit, message', [
    (lambda t: t.replace('matrix = [ [ 1681.2, 0.0, 533.0], [ 0.0, 1681.1, 948.1], '
                         '[ 0.0, 0.0, 1.0]]\n', ''),
     r'calib.toml: \[cam_01\] matrix: missing \(expected a 3x3 camera matrix'),
    (lambda t: t.replace('rotation = [ 1.69, 1.05, -0.42]', 'rotation = [ 1.69, 1.05]'),
     r'\[cam_01\] rotation: must be a Rodrigues vector .* got shape \(2,\)'),
    (lambda t: t.replace('translation = [ 0.32, 0.96, 2.89]', 'translation = "far"'),
     r'\[cam_01\] translation: must be \[tx, ty, tz\] in metres'),
    (lambda t: t.replace('distortions = [ -0.0007, 0.0022, 1e-05, 1e-05]',
                         'distortions = [ -0.0007, 0.0022]'),
     r'\[cam_01\] distortions: must be \[k1, k2, p1, p2\]'),
    (lambda t: t.replace('size = [ 1088.0, 1920.0]', 'size = [ 1088.5, 1920.0]'),
     r'\[cam_01\] size: must be two positive whole numbers'),
    (lambda t: t.replace('fisheye = false', 'fisheye = true'),
     r'\[cam_01\] fisheye: fisheye cameras are not supported'),
    (lambda t: t.replace('[ 0.0, 1681.1, 948.1]', '[ 0.0, -1681.1, 948.1]'),
     r'calib.toml: \[cam_01\]: .*fx, fy > 0'),
    (lambda t: t.replace('matrix = [', 'matrix = [[', 1),
     r'calib.toml: not valid TOML'),
    (lambda t: '[metadata]\nadjusted = false\n',
     r'calib.toml: no camera table'),
])
def test_calibration_errors_name_file_section_and_key(tmp_path, edit, message):
    with pytest.raises(CalibrationError, match=message):
        read_pose2sim_calibration(_write(tmp_path, edit(CAMERA_TABLE)))


def test_calibration_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match='cannot read the calibration'):
        read_pose2sim_calibration(tmp_path / 'none.toml')


# -- OpenPose ----------------------------------------------------------------------------------

def test_openpose_shapes_and_the_one_empty_frame(sequences):
    for sequence in sequences:
        assert sequence.pixels.shape == (100, 25, 2)
        assert sequence.confidences.shape == (100, 25)
        np.testing.assert_array_equal(sequence.frame_numbers, np.arange(100))
        # A keypoint not found has confidence 0 and NaN pixels, and only then.
        np.testing.assert_array_equal(np.isnan(sequence.pixels[..., 0]),
                                      sequence.confidences == 0.0)
        assert np.all((sequence.confidences >= 0.0) & (sequence.confidences <= 1.0))
    empty = [(n + 1, int(f)) for n, s in enumerate(sequences)
             for f in np.flatnonzero(np.all(s.confidences == 0.0, axis=1))]
    assert empty == [(3, 52)]                              # 1 of 400 frames: cam03, frame 52
    first = sequences[0]
    np.testing.assert_allclose(first.pixels[0, 0], [505.232, 431.63])
    assert first.confidences[0, 0] == pytest.approx(0.664216)


def test_openpose_to_our_joints(sequences):
    sequence = sequences[0]
    pixels, confidences = sequence.joints()
    assert pixels.shape == (100, 16, 2) and confidences.shape == (100, 16)
    assert UNOBSERVED_JOINTS == ('pelvis', 'chest')
    for joint in UNOBSERVED_JOINTS:
        assert np.all(confidences[:, JOINT_INDEX[joint]] == 0.0)
        assert np.all(np.isnan(pixels[:, JOINT_INDEX[joint]]))
    for joint, keypoint in KEYPOINT_OF_JOINT.items():
        column = BODY_25B_NAMES.index(keypoint)
        np.testing.assert_array_equal(confidences[:, JOINT_INDEX[joint]],
                                      sequence.confidences[:, column])
        np.testing.assert_array_equal(pixels[:, JOINT_INDEX[joint]], sequence.pixels[:, column])
    # The indices SOURCES.md lists for BODY_25B.
    expected = {'neck': 17, 'head': 18, 'r_shoulder': 6, 'l_shoulder': 5, 'r_elbow': 8,
                'l_elbow': 7, 'r_wrist': 10, 'l_wrist': 9, 'r_hip': 12, 'l_hip': 11,
                'r_knee': 14, 'l_knee': 13, 'r_ankle': 16, 'l_ankle': 15}
    columns = joint_columns(BODY_25B_NAMES)
    assert {j: int(columns[JOINT_INDEX[j]]) for j in expected} == expected
    assert columns[JOINT_INDEX['pelvis']] == -1 and columns[JOINT_INDEX['chest']] == -1


def _person(value: float, confidence: float) -> dict:
    return {'pose_keypoints_2d': [value, value, confidence] * 25}


def test_openpose_picks_the_most_confident_person(tmp_path):
    path = tmp_path / 'x_000000000007_keypoints.json'
    people = [_person(10.0, 0.3), _person(20.0, 0.9), {}]
    path.write_text(json.dumps({'version': 1.3, 'people': people}))
    pixels, confidences = read_openpose_frame(path)
    np.testing.assert_array_equal(pixels, np.full((25, 2), 20.0))
    np.testing.assert_array_equal(confidences, np.full(25, 0.9))
    (tmp_path / 'x_000000000003_keypoints.json').write_text('{"people": []}')
    sequence = read_openpose_folder(tmp_path)
    np.testing.assert_array_equal(sequence.frame_numbers, [3, 7])
    assert np.all(sequence.confidences[0] == 0.0) and np.all(np.isnan(sequence.pixels[0]))
    joint_pixels, joint_confidences = to_joints(sequence.pixels, sequence.confidences)
    assert joint_pixels[1, JOINT_INDEX['head']].tolist() == [20.0, 20.0]


@pytest.mark.parametrize('text, message', [
    ('{"people": [', r'f\.0001\.json: not valid JSON'),
    ('{"version": 1.3}', r'f\.0001\.json: missing the "people" list'),
    ('{"people": [{"pose_keypoints_2d": [1, 2, 3]}]}',
     r'f\.0001\.json: people\[0\]\.pose_keypoints_2d must hold 75 numbers .* got 3'),
    ('{"people": [{"pose_keypoints_2d": ' + json.dumps(['a'] * 75) + '}]}',
     r'people\[0\]\.pose_keypoints_2d must hold numbers'),
])
def test_openpose_errors_name_the_file_and_key(tmp_path, text, message):
    (tmp_path / 'f.0001.json').write_text(text)
    with pytest.raises(PoseDataError, match=message):
        read_openpose_folder(tmp_path)


def test_openpose_folder_errors(tmp_path):
    with pytest.raises(PoseDataError, match='OpenPose folder not found'):
        read_openpose_folder(tmp_path / 'nothing')
    with pytest.raises(PoseDataError, match='no OpenPose .json file'):
        read_openpose_folder(tmp_path)
    (tmp_path / 'a.0001.json').write_text('{"people": []}')
    (tmp_path / 'b.1.json').write_text('{"people": []}')
    with pytest.raises(PoseDataError, match='both are frame 1'):
        read_openpose_folder(tmp_path)


# -- TRC ---------------------------------------------------------------------------------------

def test_trc_reads_the_reference(trc):
    assert trc.positions.shape == (100, 21, 3)
    assert trc.marker_names[:3] == ('RHip', 'RKnee', 'RAnkle')
    assert trc.marker_names[-1] == 'LWrist' and len(set(trc.marker_names)) == 21
    assert trc.frame_rate_hz == 60.0
    np.testing.assert_array_equal(trc.frame_numbers, np.arange(1, 101))
    np.testing.assert_allclose(trc.times_s, np.arange(1, 101) / 60.0)
    assert np.all(np.isfinite(trc.positions))               # no gaps
    # SOURCES.md: the Head marker at frame 1 is at world (-1.25, -0.06, 1.70) m.
    head = pose2sim_trc_to_world(trc.positions[0, trc.marker_names.index('Head')])
    np.testing.assert_allclose(head, [-1.25, -0.06, 1.70], atol=0.01)


def test_trc_world_frame_and_joints(trc):
    assert np.linalg.det(WORLD_FROM_POSE2SIM_TRC) == pytest.approx(1.0)   # a rotation
    world = pose2sim_trc_to_world(trc.positions)
    np.testing.assert_array_equal(world, trc.positions[..., [2, 0, 1]])
    # Z is up in the world: the head is above the ankles in every frame.
    names = trc.marker_names
    assert np.all(world[:, names.index('Head'), 2] > world[:, names.index('RAnkle'), 2] + 1.0)
    joints = pose2sim_trc_joints(trc)
    assert joints.shape == (100, 16, 3)
    for j, joint in enumerate(JOINT_NAMES):
        if joint in UNOBSERVED_JOINTS:
            assert np.all(np.isnan(joints[:, j]))
        else:
            np.testing.assert_array_equal(joints[:, j],
                                          world[:, names.index(KEYPOINT_OF_JOINT[joint])])


TRC_TEXT = ('PathFileType\t4\t(X/Y/Z)\tt.trc\n'
            'DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n'
            '30\t30\t2\t2\tmm\n'
            'Frame#\tTime\tA\t\t\tB\t\t\n'
            '\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n'
            '\n'
            '1\t0.0\t1000\t2000\t3000\t4\t5\t6\n'
            '2\t0.033\t1\t2\t3\n')


def test_trc_units_and_gaps(tmp_path):
    path = tmp_path / 't.trc'
    path.write_text(TRC_TEXT)
    data = read_trc(path)
    assert data.marker_names == ('A', 'B') and data.frame_rate_hz == 30.0
    np.testing.assert_allclose(data.positions[0], [[1.0, 2.0, 3.0], [0.004, 0.005, 0.006]])
    assert np.all(np.isnan(data.positions[1, 1]))            # trailing gap: empty fields


@pytest.mark.parametrize('edit, message', [
    (lambda t: t.replace('30\t30\t2\t2\tmm', '30\t30\t2\t3\tmm'),
     r't\.trc: header NumMarkers = 3 but line 4 names 2 markers'),
    (lambda t: t.replace('30\t30\t2\t2\tmm', '30\t30\t3\t2\tmm'),
     r't\.trc: header NumFrames = 3 but the file has 2 frames'),
    (lambda t: t.replace('\tmm\n', '\tinch\n'), r"t\.trc: header Units = 'inch'"),
    (lambda t: t.replace('2\t0.033\t1', '2\t0.033\tx'), r't\.trc: line 8: a field is not a'),
    (lambda t: t.replace('PathFileType', 'Hello'), r't\.trc: not a TRC file'),
    (lambda t: t.replace('DataRate', 'Rate'), r't\.trc: header line 2/3: DataRate missing'),
])
def test_trc_errors_name_the_file(tmp_path, edit, message):
    path = tmp_path / 't.trc'
    path.write_text(edit(TRC_TEXT))
    with pytest.raises(PoseDataError, match=message):
        read_trc(path)


# -- conventions, checked by reprojection ------------------------------------------------------

def test_reference_reprojects_onto_the_keypoints(views, sequences, trc):
    """TRC axes and frame offset: the reference lands on OpenPose's keypoints in every view.

    All 21 markers, keypoints with confidence > 0.5: SOURCES.md measured 11.3, 7.7, 17.1 and
    8.6 px; a wrong axis order or a frame off gives tens of pixels more.
    """
    world = pose2sim_trc_to_world(trc.positions)             # (100, 21, 3), TRC order
    columns = [BODY_25B_NAMES.index(name) for name in trc.marker_names]
    video = trc.frame_numbers - POSE2SIM_TRC_FRAME_OFFSET
    assert video.tolist() == list(range(100))
    medians = []
    for view, sequence in zip(views, sequences, strict=True):
        projected = view.project(world.reshape(-1, 3)).reshape(world.shape[:2] + (2,))
        observed = sequence.pixels[video][:, columns]
        keep = sequence.confidences[video][:, columns] > 0.5
        medians.append(np.median(np.linalg.norm(projected - observed, axis=-1)[keep]))
    np.testing.assert_allclose(medians, [11.3, 7.7, 17.1, 8.6], atol=0.1)
    assert max(medians) < 20.0


# -- the benchmark -----------------------------------------------------------------------------

def test_demo_alignment(demo):
    assert demo.pixels.shape == (4, 100, 16, 2) and demo.confidences.shape == (4, 100, 16)
    assert demo.reference.shape == (100, 16, 3)
    assert np.all(np.isfinite(demo.reference[:, JOINT_INDEX['head']]))
    medians = bench_pose2sim.reprojection_medians_px(demo)
    assert max(medians) < 20.0


def test_dlt_pair_medians_as_the_bench_reports(demo):
    """benchmarks/results/pose2sim.md: OpenCV DLT medians 2.62 (cam_01 + cam_04) to 7.07 cm."""
    medians, counts = {}, {}
    for pair in bench_pose2sim.camera_pairs(demo):
        label = bench_pose2sim.pair_label(demo, pair)
        dlt = bench_pose2sim.run_method(demo, pair, bench_pose2sim.triangulate_opencv_dlt)
        ours = bench_pose2sim.run_method(demo, pair, bench_pose2sim.triangulate_stereo_mocap)
        stats, own = bench_pose2sim.error_stats(dlt), bench_pose2sim.error_stats(ours)
        medians[label], counts[label] = stats.median_cm, stats.count
        assert own.count == stats.count                      # the same joint-frames
        assert abs(own.median_cm - stats.median_cm) < 0.3
        assert 2.0 < stats.median_cm < stats.p90_cm < 20.0
    assert len(medians) == 6
    assert medians['cam_01 + cam_04'] == pytest.approx(2.62, abs=0.02)
    assert medians['cam_01 + cam_03'] == pytest.approx(7.07, abs=0.02)
    assert min(medians, key=medians.get) == 'cam_01 + cam_04'
    assert max(medians, key=medians.get) == 'cam_01 + cam_03'
    assert counts['cam_01 + cam_04'] == 1344


def test_issue_figures_are_one_frame_off(demo_dir):
    """The issue's 2.7 / 8.0 cm come back with the TRC compared one frame later."""
    check = bench_pose2sim.check_offset(demo_dir, POSE2SIM_TRC_FRAME_OFFSET + 1)
    assert check.dlt_pair_cm[2] == pytest.approx(2.7, abs=0.05)     # cam_01 + cam_04
    assert check.dlt_pair_cm[1] == pytest.approx(8.0, abs=0.05)     # cam_01 + cam_03


def test_a_method_slots_in(demo):
    """A third method (the skeleton fit) is one PairMethod; here one that returns the truth."""
    def oracle(views, pixels, confidences):
        assert len(views) == 2 and pixels.shape == (2, 100, 16, 2)
        assert confidences.shape == (2, 100, 16)
        return demo.reference.copy()

    errors = bench_pose2sim.run_method(demo, (0, 3), oracle)
    stats = bench_pose2sim.error_stats(errors)
    assert stats.median_cm == 0.0 and stats.count == 14 * 100
    assert list(bench_pose2sim.METHODS) == ['OpenCV DLT', 'stereo_mocap triangulate',
                                            'skeleton fit', 'skeleton fit, refined']


def test_target_explanations(demo):
    """The measurements behind benchmarks/results/pose2sim.md's 'Why' of the 0.8x miss."""
    # The reference is Pose2Sim's confidence-weighted DLT of all four views.
    weighted = bench_pose2sim.error_stats(bench_pose2sim.errors_cm(
        bench_pose2sim.weighted_dlt_all_views(demo), demo.reference))
    assert weighted.median_cm < 0.05 and weighted.count == 1400
    # No fixed skeleton gets closer to it than about 1.3 cm median.
    floor = bench_pose2sim.error_stats(bench_pose2sim.rigid_floor(demo))
    assert floor.median_cm == pytest.approx(1.31, abs=0.05)
    # Per-view biases: the reference sits (+20, +16) px off cam_03's keypoints on average.
    bias = bench_pose2sim.reprojection_bias_px(demo)
    assert bias[2] == pytest.approx((19.8, 16.2), abs=0.5)
    assert max(abs(b) for b in bias[3]) < 3.0
    # Half of a pair's DLT error is each joint's constant offset; more along the depth.
    pair = (0, 3)
    dlt = bench_pose2sim.estimate_pair(demo, pair, bench_pose2sim.triangulate_opencv_dlt)
    constant_free = bench_pose2sim.without_constant_offsets_cm(dlt, demo.reference)
    assert bench_pose2sim.error_stats(constant_free).median_cm == pytest.approx(1.66, abs=0.02)
    along, across = bench_pose2sim.depth_share_cm(demo, pair, dlt)
    assert along > across > 0.0


def test_bench_writes_its_table(demo_dir, tmp_path, capsys, monkeypatch):
    # The triangulation methods only: the skeleton fit takes ~3 s a pair, and its figure is
    # checked on one pair in test_keypoint_fit.py.
    monkeypatch.setattr(bench_pose2sim, 'METHODS', {
        name: bench_pose2sim.METHODS[name] for name in ('OpenCV DLT',
                                                         'stereo_mocap triangulate')})
    out = tmp_path / 'pose2sim.md'
    assert bench_pose2sim.main(['--data', str(demo_dir), '--out', str(out)]) == 0
    text = out.read_text()
    assert '| cam_01 + cam_04 | 106 | 2.62 / 7.32, 1344 |' in text
    assert 'Command: `make bench-pose2sim`' in text and 'Commit measured:' in text
    assert '## Frame alignment' in text and '| 1 (Pose2Sim) |' in text
    assert bench_pose2sim.main(['--data', str(tmp_path / 'none')]) == 2
