"""Counters, not just throttled lines: the core's counts, the health made of them, /diagnostics.

The unit tests count in the core objects where the decisions are made. The graph test runs
the trackers, the triangulator and the solver as processes over DDS (``test_nodes_graph``'s
``Graph``: own ROS_DOMAIN_ID, bounded waits, every process stopped) and feeds them bad
images, a silent camera, then silence on both, reading the nodes' ``/diagnostics``.
"""

import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, Image, JointState
from test_nodes_graph import STARTUP_TIMEOUT_S, Graph, _camera_info_msgs

from stereo_mocap.core.health import ERROR, OK, WARN, CauseCounts, HealthWatch
from stereo_mocap.core.sync import HintGate, SilenceWatch, StampOrder, StampPairer
from stereo_mocap.ros import conversions

MS = 1_000_000


def test_cause_counts_say_which_cause_is_new():
    counts = CauseCounts('bad_image.')
    assert counts.add('size') and not counts.add('size') and counts.add('encoding')
    assert counts.counters() == {'bad_image.size': 2, 'bad_image.encoding': 1}
    assert counts.total == 3


def test_health_is_the_growth_of_the_problem_counters_and_the_conditions():
    watch = HealthWatch(warn_on=('late',), error_on=('bad_image.',))
    assert watch.report({'images': 5, 'late': 0}).level == OK
    health = watch.report({'images': 9, 'late': 2, 'bad_image.size': 1})
    assert health.level == ERROR and health.level_name == 'ERROR'
    assert health.message == ('1 bad_image.size since the last report; 2 late since the last '
                              'report')
    assert health.summary() == 'images 9, late 2, bad_image.size 1'
    # Totals that did not grow are history, not a problem now.
    assert watch.report({'images': 12, 'late': 2, 'bad_image.size': 1}).message == 'ok'
    health = watch.report({'images': 12, 'late': 2}, [(WARN, 'right camera silent')])
    assert (health.level, health.message) == (WARN, 'right camera silent')


def test_stamp_order_and_hint_gate_count_by_cause():
    order = StampOrder(reset_jump_s=1.0)
    for stamp in (10, 20, 20, 15, 30):
        order.check(stamp * MS)
    order.check(30 * MS - 2_000 * MS)          # 2 s back: a new sequence
    assert order.counters() == {'late': 1, 'duplicate': 1, 'reset': 1}
    gate = HintGate()
    gate.push(0, 'a', 0.0)
    gate.release(0.0)
    gate.offer(5 * MS, None)     # from an image it never released: ignored, not read
    gate.push(0, 'again', 0.01)
    assert gate.counters() == {'hint_waits': 0, 'hint_timeouts': 0, 'unknown_hints': 1,
                               'late': 0, 'duplicate': 1, 'reset': 0}


def test_pairer_counts_one_view_pairs_and_each_silence_of_a_camera():
    pairer = StampPairer(tolerance_ns=MS, buffer_size=100, camera_timeout_s=0.25)
    step = 100 * MS
    for k in range(3):
        pairer.add('left', k * step, k)
        pairer.add('right', k * step, k)
    assert pairer.silent is None
    for k in range(3, 8):                        # the right camera stops
        pairer.add('left', k * step, k)
    assert pairer.silent == 'right'
    pairer.add('right', 8 * step, 8)             # back (before the left's frame 8) ...
    assert pairer.add('left', 8 * step, 8).pair is not None   # ... a pair again
    assert pairer.silent is None
    for k in range(9, 14):                       # stops again
        pairer.add('left', k * step, k)
    pairer.add('left', 13 * step, 13)            # a duplicate
    counters = pairer.counters()
    assert counters['silent.right'] == 2 and counters['silent.left'] == 0
    assert counters['one_view'] == pairer.alone > 0 and counters['pairs'] == 4
    assert counters['duplicate'] == 1 and counters['late'] == 0


def test_silence_watch_needs_a_clock_when_both_cameras_stop():
    watch = SilenceWatch(0.5)
    assert watch.silent(10.0) == ()              # never heard: not started, not silent
    watch.heard('left', 10.0)
    watch.heard('right', 10.0)
    watch.heard('left', 10.4)
    assert watch.silent(10.6) == ('right',)
    assert watch.silent(11.0) == ('left', 'right') and watch.episodes == 1
    assert watch.silent(11.5) == ('left', 'right') and watch.episodes == 1   # the same one
    assert watch.quiet_for('right', 11.5) == pytest.approx(1.5)
    watch.heard('right', 12.0)
    watch.silent(12.0)
    watch.silent(13.0)
    assert watch.episodes == 2


def test_tracker_warns_while_its_images_have_stopped(context, monkeypatch):
    # A camera (or its driver, or the bag) that stops sending: the tracker itself says so on
    # /diagnostics, with the topic and its publisher count, and counts the episode.
    import rclpy

    from stereo_mocap.nodes import lk_tracker

    monkeypatch.setattr(lk_tracker, 'IMAGES_TIMEOUT_S', 0.2)
    node = lk_tracker.LkTracker(context=context, namespace='/stereo/left')
    camera = rclpy.create_node('camera', context=context)
    try:
        info = _camera_info_msgs(0)[0]
        node._on_camera_info(info)
        blank = np.full((info.height, info.width), 16, np.uint8)
        assert node._report().level == OK          # no image yet: not started, not silent
        node._on_image(conversions.array_to_image(blank, 'mono8', 1_000 * MS, 'left'))
        time.sleep(0.3)
        health = node._report()
        assert health.level == WARN and health.counters['images_silent'] == 1
        assert 'no image on /stereo/left/image_raw for 0.' in health.message
        assert '(no publisher)' in health.message, health.message
        camera.create_publisher(Image, '/stereo/left/image_raw', 10)
        end = time.monotonic() + 5.0
        while node.count_publishers('/stereo/left/image_raw') < 1 and time.monotonic() < end:
            time.sleep(0.05)
        assert '(1 publisher(s) up: the camera stopped sending' in node._report().message
        node._on_image(conversions.array_to_image(blank, 'mono8', 1_050 * MS, 'left'))
        health = node._report()
        assert health.level == OK and health.counters['images_silent'] == 1, health.message
    finally:
        camera.destroy_node()
        node.destroy_node()


# ------------------------------------------------------------------------------ over DDS


@pytest.fixture
def graph(tmp_path):
    """A ``Graph`` on a domain no one else uses now; all its processes stop cleanly.

    Other runs on this machine pick their domains at random from the same range: a source
    of theirs on ours fed these trackers its frames once. So a domain where the watcher
    sees another node within a second is given up for another.
    """
    for _ in range(5):
        graph = Graph(tmp_path)
        end = time.monotonic() + 1.0
        graph.spin_until(lambda end=end: time.monotonic() > end, 5.0, 'discovery')
        if set(graph.node.get_node_names()) <= {graph.node.get_name()}:
            break
        graph.close()
    try:
        yield graph
    finally:
        codes = graph.close()
    assert all(code == 0 for code in codes.values()), (
        codes, {label: graph.log(label)[-2000:] for label in codes})


def test_diagnostics_count_bad_images_and_name_the_silent_cameras(graph):
    for side in ('left', 'right'):
        graph.start(f'tracker_{side}', 'lk_tracker', '-r', f'__ns:=/stereo/{side}',
                    '-p', 'hint_wait_s:=0.0')
    graph.start('triangulator', 'triangulator')
    graph.start('solver', 'skeleton_solver')
    node = graph.node
    statuses: dict[str, object] = {}

    history: list = []       # the triangulator's reports, in order

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            statuses[status.name] = status
            if status.name == '/triangulator':
                history.append(status)

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics,
                             QoSProfile(depth=50))
    joint_states: list[float] = []
    node.create_subscription(JointState, '/skeleton/joint_states',
                             lambda msg: joint_states.append(time.monotonic()),
                             QoSProfile(depth=100))
    image_pubs = {side: node.create_publisher(Image, f'/stereo/{side}/image_raw', 10)
                  for side in ('left', 'right')}
    info_pubs = {side: node.create_publisher(CameraInfo, f'/stereo/{side}/camera_info', 10)
                 for side in ('left', 'right')}
    names = ('/stereo/left/lk_tracker', '/stereo/right/lk_tracker', '/triangulator',
             '/skeleton_solver')
    graph.spin_until(lambda: (all(pub.get_subscription_count() >= 1
                                  for pub in image_pubs.values())
                              and all(pub.get_subscription_count() >= 2
                                      for pub in info_pubs.values())
                              and node.count_subscribers('/skeleton/points') >= 1
                              and all(name in statuses for name in names)),
                     STARTUP_TIMEOUT_S, 'the nodes and their first /diagnostics')
    infos = dict(zip(('left', 'right'), _camera_info_msgs(0), strict=True))
    blank = np.full((480, 640), 16, np.uint8)
    stamp_ns = 1_000_000_000

    def send(sides, frames: int) -> None:
        nonlocal stamp_ns
        for _ in range(frames):
            for side in sides:
                info_pubs[side].publish(infos[side])
                image_pubs[side].publish(conversions.array_to_image(
                    blank, 'mono8', stamp_ns, f'{side}_optical'))
            stamp_ns += 50 * MS
            end = time.monotonic() + 0.05
            graph.spin_until(lambda end=end: time.monotonic() > end, 5.0, 'a frame period')

    send(('left', 'right'), 10)
    graph.spin_until(lambda: len(joint_states) >= 3, 20.0, 'joint states of the good pairs')
    # Two causes within the default 2 s throttle: both are logged (each cause's first).
    wrong_encoding = conversions.array_to_image(blank, 'mono8', stamp_ns, 'left_optical')
    wrong_encoding.encoding = '32FC1'
    wrong_size = conversions.array_to_image(blank[:240, :320], 'mono8', stamp_ns + 1,
                                            'left_optical')
    for msg in (wrong_encoding, wrong_size, wrong_size):
        image_pubs['left'].publish(msg)

    def left_tracker(level: int) -> bool:
        status = statuses['/stereo/left/lk_tracker']
        values = {kv.key: kv.value for kv in status.values}
        return (status.level == bytes([level]) and values.get('bad_image.encoding') == '1'
                and values.get('bad_image.size') == '2')

    graph.spin_until(lambda: left_tracker(ERROR), 20.0, 'the left tracker to report ERROR')
    errors = [line for line in graph.log('tracker_left').splitlines() if '[ERROR]' in line]
    assert any("'32FC1' is not supported" in line for line in errors), errors
    assert any('got 320x240' in line for line in errors), errors
    graph.spin_until(lambda: left_tracker(OK), 20.0, 'the left tracker back to OK')

    stamp_ns += 100 * MS
    reports = len(history)
    # (Both were silent before too, while the bad images were checked.)
    episodes = int({kv.key: kv.value for kv in statuses['/triangulator'].values}['both_silent'])
    alone_from = stamp_ns
    send(('left',), 24)                           # 1.2 s: the right camera silent

    def triangulator(level: int, text: str) -> bool:
        status = statuses['/triangulator']
        return status.level == bytes([level]) and text in status.message

    def values(status) -> dict[str, str]:
        return {kv.key: kv.value for kv in status.values}

    # The steady clock may name the right camera before the pairer, which goes by the left
    # camera's stamps, releases its first one-view pair: wait for both.
    graph.spin_until(lambda: any(
        status.level == bytes([WARN]) and 'right camera silent' in status.message
        for status in history[reports:]) and values(statuses['/triangulator'])[
            'silent.right'] == '1', 20.0, 'the triangulator to name the silent right camera')
    assert int(values(statuses['/triangulator'])['one_view']) > 0
    # Then the right tracker's backlog: frames the left view already went on alone past.
    # Stale: dropped and counted, never released back in time.
    graph.spin_until(lambda: int(values(statuses['/triangulator'])['one_view']) >= 20, 20.0,
                     'the left frames out alone')
    for k in range(2, 6):
        image_pubs['right'].publish(conversions.array_to_image(
            blank, 'mono8', alone_from + k * 50 * MS, 'right_optical'))
        end = time.monotonic() + 0.05
        graph.spin_until(lambda end=end: time.monotonic() > end, 5.0, 'a frame period')
    graph.spin_until(lambda: values(statuses['/triangulator'])['stale'] == '4', 20.0,
                     "the right tracker's backlog dropped as stale")
    assert any('stale since the last report' in status.message
               and status.level >= bytes([WARN]) for status in history), history[-1].message
    # Now both: nothing reaches the triangulator, nothing leaves the solver.
    graph.spin_until(lambda: triangulator(ERROR, 'both cameras silent'), 20.0,
                     'the triangulator to report both cameras silent')
    message = statuses['/triangulator'].message
    assert '/stereo/left/joints_2d' in message and '/stereo/right/joints_2d' in message
    silent_since = time.monotonic()
    end = silent_since + 1.5
    graph.spin_until(lambda: time.monotonic() > end, 5.0, 'a while of silence')
    assert not [t for t in joint_states if t > silent_since], 'joint states went on'
    # The solver says why its joint states stopped.
    graph.spin_until(lambda: statuses['/skeleton_solver'].level == bytes([WARN])
                     and 'no /skeleton/points for' in statuses['/skeleton_solver'].message
                     and int(values(statuses['/skeleton_solver'])['points_silent']) >= 1,
                     5.0, 'the solver to report that no points come')
    assert int(values(statuses['/triangulator'])['both_silent']) == episodes + 1

    graph.stop()
    summary = [line for line in graph.log('tracker_left').splitlines()
               if 'lk_tracker.counters' in line]
    assert len(summary) == 1 and 'bad_image.encoding 1, bad_image.size 2' in summary[0], summary
    log = graph.log('triangulator').splitlines()
    assert any('triangulator.counters' in line and f'both_silent {episodes + 1}' in line
               and 'stale 4' in line for line in log)
    assert any('[WARN]' in line and 'stale, dropped (1 so far' in line for line in log), log
