"""The nodes' share of the one code path, in process: the tracker's hint gate, the person
topic from the triangulator to the solver, the triangulator's tracker parameters and the
parameters file.

The nodes run on a private rclpy context (no other process); messages are handed to their
callbacks, or travel inside the process through the executor the nodes spin in.
"""

import math
import time

import numpy as np
import pytest
import yaml
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo

from stereo_mocap.core.body.skeleton import NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints
from stereo_mocap.nodes.run import make_executor
from stereo_mocap.ros import conversions
from stereo_mocap.ros.graph import DEFAULT_PARAMS_FILE

STAMP0 = 1_000_000_000
STEP = 50_000_000


def _infos(stamp_ns: int = STAMP0) -> tuple[CameraInfo, CameraInfo]:
    left, right = stereo_camera_infos(StereoRig.parallel(640, 480, 500.0, 0.3))
    return (conversions.camera_info_to_msg(left, stamp_ns, 'left_optical'),
            conversions.camera_info_to_msg(right, stamp_ns, 'right_optical'))


def _spin(executor, done, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.02)
    return True


# ------------------------------------------------------------------------------ the tracker


def _tracker_image(k: int):
    """The left tracker's k-th image: a blank 640 x 480 mono8 frame, STEP apart."""
    return conversions.array_to_image(np.full((480, 640), 16, np.uint8), 'mono8',
                                      STAMP0 + k * STEP, 'left_optical')


def _tracker_hint(k: int):
    """The hint computed from the k-th image's pair: every joint PREDICTED at (100, 100)."""
    hints = MarkerHints(np.full((NUM_JOINTS, 2), 100.0),
                        np.full(NUM_JOINTS, TrackState.PREDICTED, np.uint8))
    return conversions.hints_to_cloud(hints, STAMP0 + k * STEP, 'left_optical')


def test_tracker_node_waits_for_the_hint_of_the_previous_image(context):
    from stereo_mocap.nodes.lk_tracker import LkTracker

    node = LkTracker(context=context, namespace='/stereo/left',
                     parameter_overrides=[Parameter('hint_wait_s', value=0.3)])
    executor = make_executor(context)         # the nodes' own executor (timers in callbacks)
    executor.add_node(node)
    published: list[int] = []
    node._pub.publish = lambda msg: published.append(conversions.stamp_to_ns(msg.header.stamp))
    image_msg, hint_msg = _tracker_image, _tracker_hint
    try:
        node._on_image(image_msg(0))
        assert published == [STAMP0]                       # the first image: no hint to wait for
        node._on_image(image_msg(1))
        assert published == [STAMP0]                       # waits for image 0's hint ...
        node._on_hint(hint_msg(0))
        assert published == [STAMP0, STAMP0 + STEP]        # ... and goes with it
        node._on_image(image_msg(2))
        started = time.monotonic()
        assert _spin(executor, lambda: len(published) == 3, 5.0)   # the timer releases it
        assert time.monotonic() - started >= 0.25
        assert node._gate.timeouts == 1 and node._gate.waits == 2
        # An image at or before the last (late, or sent twice) is dropped, never published.
        node._on_image(image_msg(1))
        node._on_image(image_msg(2))
        assert len(published) == 3 and node._gate.order.dropped == 2
        # A jump back of more than reset_jump_s (1 s) starts a new sequence at once.
        node._on_image(image_msg(-30))
        assert published[-1] == STAMP0 - 30 * STEP
    finally:
        executor.shutdown()
        node.destroy_node()


def test_tracker_node_waits_with_one_timer_however_many_images(context):
    # A timer created and destroyed per wait stayed in rclpy's callback group (a weak
    # reference each, never dropped): the trackers grew 11-12 MB in make bench-soak's 30
    # minutes at 60 fps. Every image here waits for the previous one's hint.
    from stereo_mocap.nodes.lk_tracker import LkTracker

    node = LkTracker(context=context, namespace='/stereo/left',
                     parameter_overrides=[Parameter('hint_wait_s', value=0.3)])
    published: list[int] = []
    node._pub.publish = lambda msg: published.append(conversions.stamp_to_ns(msg.header.stamp))
    try:
        node._on_image(_tracker_image(0))
        entities = len(node.default_callback_group.entities)
        timers = len(list(node.timers))
        for k in range(1, 300):
            node._on_image(_tracker_image(k))       # waits for hint k - 1: the timer is armed
            node._on_hint(_tracker_hint(k - 1))     # ... and goes with it
        assert len(published) == 300 and node._gate.waits == 299
        assert len(list(node.timers)) == timers
        assert len(node.default_callback_group.entities) == entities
    finally:
        node.destroy_node()


def test_solver_holds_a_pairs_points_until_that_pairs_person_while_calibrating(context):
    # The triangulator publishes a changed person before that pair's points, on another
    # topic; here the points come first (as they did under load): the solver waits for the
    # person and solves on it, as the pipeline does.
    from stereo_mocap.core.sync import PersonSkeleton
    from stereo_mocap.nodes.skeleton_solver import SkeletonSolver

    solver = SkeletonSolver(context=context)
    solved: list[tuple[int, np.ndarray]] = []   # (stamp, the skeleton solved on)
    solver._joint_pub.publish = lambda msg: solved.append(
        (conversions.stamp_to_ns(msg.header.stamp), solver._solver.skeleton.offsets.copy()))
    first, second = Skeleton.from_height(1.7), Skeleton.from_height(1.8)
    points = first.rest_positions()
    states = np.full(NUM_JOINTS, TrackState.TRACKED, np.uint8)
    nan = np.full(NUM_JOINTS, np.nan)

    def cloud(stamp_ns: int):
        return conversions.joints_to_cloud(points, states, nan, nan, stamp_ns, 'world')

    try:
        solver._on_person(conversions.person_to_msg(PersonSkeleton(first, 1, False,
                                                                   stamp_ns=STAMP0)))
        solver._on_points(cloud(STAMP0))                   # its person is there: solved
        solver._on_points(cloud(STAMP0 + STEP))            # its person is not: held
        assert [stamp for stamp, _ in solved] == [STAMP0]
        solver._on_person(conversions.person_to_msg(PersonSkeleton(second, 2, False,
                                                                   stamp_ns=STAMP0 + STEP)))
        assert [stamp for stamp, _ in solved] == [STAMP0, STAMP0 + STEP]
        np.testing.assert_array_equal(solved[1][1], second.offsets)
        # A pair whose person did not change goes out with the next points at the latest.
        solver._on_points(cloud(STAMP0 + 2 * STEP))
        solver._on_points(cloud(STAMP0 + 3 * STEP))
        assert [stamp for stamp, _ in solved][-1] == STAMP0 + 2 * STEP
        # Calibrated: no more waiting.
        solver._on_person(conversions.person_to_msg(PersonSkeleton(second, 3, True,
                                                                   stamp_ns=STAMP0 + 3 * STEP)))
        solver._on_points(cloud(STAMP0 + 4 * STEP))
        assert [stamp for stamp, _ in solved][-2:] == [STAMP0 + 3 * STEP, STAMP0 + 4 * STEP]
    finally:
        solver.destroy_node()


# ------------------------------------------------------------------------------ one camera down


def test_triangulator_goes_on_with_one_view_while_a_camera_is_silent(context):
    # The right tracker stops for 3 s mid-run: after camera_timeout_s (0.5 s) the
    # triangulator reconstructs from the left view alone, every frame, every joint PREDICTED
    # (one view, depth from the body) or LOST, never TRACKED, the silent camera named; both
    # views again from the right's first frame back.
    from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
    from stereo_mocap.core.tracking.lk_tracker import MarkerTracker
    from stereo_mocap.nodes.triangulator import Triangulator

    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=5.0))
    node = Triangulator(context=context)
    published: list[tuple[int, np.ndarray]] = []
    node._points_pub.publish = lambda msg: published.append(
        (conversions.stamp_to_ns(msg.header.stamp), conversions.cloud_to_joints(msg).states))
    warnings: list[str] = []
    node.get_logger().warn = lambda text, **_: warnings.append(text)
    infos = stereo_camera_infos(scene.rig)
    trackers = (MarkerTracker(), MarkerTracker())
    silent = range(40, 130)                               # frames, 3 s at 30 fps
    try:
        for side, info in zip(('left', 'right'), infos, strict=True):
            node._on_camera_info(side, conversions.camera_info_to_msg(
                info, STAMP0, f'{side}_optical'))
        for k in range(scene.num_frames):
            frame = scene.frame(k)
            stamp_ns = STAMP0 + round(frame.truth.stamp_s * 1e9)
            for side, tracker, image in zip(('left', 'right'), trackers,
                                            (frame.left_image, frame.right_image), strict=True):
                if side == 'right' and k in silent:
                    continue
                observation = tracker.update(image, None, frame.truth.stamp_s)
                node._on_joints(side, conversions.observation_to_cloud(
                    observation, stamp_ns, f'{side}_optical'))
    finally:
        node.destroy_node()
    by_frame = {round((stamp - STAMP0) * 1e-9 * 30): states for stamp, states in published}
    assert any('right camera silent' in text for text in warnings), warnings
    alone = [k for k in silent if k in by_frame]
    assert alone and alone[0] <= 40 + 16 and alone[-1] == silent[-1]   # within 0.5 s on
    assert alone == list(range(alone[0], silent[-1] + 1))   # the output goes on, every frame
    for k in alone:
        assert not np.any(by_frame[k] == TrackState.TRACKED)
        assert np.count_nonzero(by_frame[k] == TrackState.PREDICTED) >= 12
    back = silent[-1] + 1
    assert np.count_nonzero(by_frame[back + 1] == TrackState.TRACKED) >= 14
    stamps = [stamp for stamp, _ in published]
    assert stamps == sorted(set(stamps))                   # strictly monotonic


# ------------------------------------------------------------------------------ the person


def test_triangulator_publishes_the_person_and_the_solver_uses_it(context):
    from stereo_mocap.nodes.skeleton_solver import SkeletonSolver
    from stereo_mocap.nodes.triangulator import Triangulator

    triangulator = Triangulator(context=context, parameter_overrides=[
        Parameter('skeleton.body_height_m', value=1.9)])
    solver = SkeletonSolver(context=context,
                            parameter_overrides=[Parameter('body_height_m', value=1.75)])
    executor = make_executor(context)
    executor.add_node(triangulator)
    executor.add_node(solver)
    try:
        assert solver.person is None
        for side, info in zip(('left', 'right'), _infos(), strict=True):
            triangulator._on_camera_info(side, info)
        # Latched and reliable: the solver gets the prior as soon as the rig is known.
        assert _spin(executor, lambda: solver.person is not None, 10.0)
        person = solver.person
        assert person.version == 0 and not person.calibrated
        expected = Skeleton.from_height(1.9)          # the person model's prior
        np.testing.assert_array_equal(person.skeleton.offsets, expected.offsets)
        np.testing.assert_array_equal(solver._solver.skeleton.offsets, expected.offsets)
    finally:
        executor.shutdown()
        triangulator.destroy_node()
        solver.destroy_node()


def test_triangulator_skeleton_parameters_are_validated(context):
    from stereo_mocap.nodes.triangulator import Triangulator

    with pytest.raises(StereoMocapError, match='lost_min_joints'):
        Triangulator(context=context, parameter_overrides=[
            Parameter('skeleton.lost_min_joints', value=40)])
    node = Triangulator(context=context, parameter_overrides=[
        Parameter('skeleton.fit.iterations', value=3),
        Parameter('skeleton.motion.max_speed', value=[2.0, 5.0])])
    try:
        assert node._skeleton_config.fit.iterations == 3
        assert node._skeleton_config.motion.max_speed == (2.0, 5.0)
        descriptor = node.describe_parameter('skeleton.fit.iterations')
        assert 'Levenberg-Marquardt' in descriptor.description and descriptor.read_only
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------ parameters


# The parameters file's deliberate departures from a node's defaults.
_YAML_DEPARTURES = {'triangulator': {'sync_buffer_size'}}


def _flat(tree: dict, prefix: str = '') -> dict:
    out = {}
    for key, value in tree.items():
        if key == 'qos_overrides':
            continue
        if isinstance(value, dict):
            out.update(_flat(value, f'{prefix}{key}.'))
        else:
            out[prefix + key] = value
    return out


def _commented_skeleton_block(text: str) -> dict:
    """The triangulator's ``# skeleton:`` block of the parameters file, uncommented."""
    lines = text.splitlines()
    start = lines.index('    # skeleton:')
    block = []
    for line in lines[start:]:
        if not line.startswith('    # ') or (block and not line.startswith('    #  ')):
            break
        block.append(line[len('    # '):])
    return _flat(yaml.safe_load('\n'.join(block)))


@pytest.mark.parametrize('node_name, module, cls', [
    ('lk_tracker', 'lk_tracker', 'LkTracker'),
    ('triangulator', 'triangulator', 'Triangulator'),
    ('skeleton_solver', 'skeleton_solver', 'SkeletonSolver'),
])
def test_yaml_lists_every_parameter_with_the_nodes_default(context, node_name, module, cls):
    import importlib

    text = DEFAULT_PARAMS_FILE.read_text()
    listed = _flat(yaml.safe_load(text)[f'/**/{node_name}']['ros__parameters'])
    node = getattr(importlib.import_module(f'stereo_mocap.nodes.{module}'), cls)(
        context=context)
    try:
        names = [name for name in node._parameters
                 if name not in ('use_sim_time', 'start_type_description_service')
                 and not name.startswith('qos_overrides.')]
        # Parameters without a default (the triangulator's world pose) are described in a
        # comment of the yaml, not set there.
        unset = [name for name in names
                 if node._parameters[name].type_ == Parameter.Type.NOT_SET]
        declared = {name: node.get_parameter(name).value for name in names
                    if name not in unset}
    finally:
        node.destroy_node()
    assert all(name in text for name in unset), unset
    # The skeleton tracker's parameters are listed commented out: the graph runs the code's
    # defaults, which its owner tunes, exactly as StereoPipeline does.
    documented = dict(listed)
    if node_name == 'triangulator':
        documented.update(_commented_skeleton_block(text))
    missing = sorted(set(declared) - set(documented))
    assert not missing, (f'config/stereo_mocap.yaml lacks {node_name} parameters {missing} '
                         f'(defaults: {[declared[m] for m in missing]})')
    assert not sorted(set(documented) - set(declared)), 'the yaml lists undeclared parameters'
    departures = _YAML_DEPARTURES.get(node_name, set())
    for name, value in listed.items():
        if name in departures:
            continue
        default = declared[name]
        if isinstance(default, float):
            # The yaml must not silently override a default set in code (the graph would then
            # differ from StereoPipeline, which runs on the code's defaults).
            assert isinstance(value, float) and math.isclose(value, default, rel_tol=1e-12), (
                name, value, default)
        else:
            assert type(value) is type(default) and value == default, (name, value, default)
