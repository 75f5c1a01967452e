"""The graph description and `make demo` (the live graph) end to end."""

import ast
import itertools
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from stereo_mocap.cli import bench_demo_loop, demo
from stereo_mocap.ros.bag_io import BagReader
from stereo_mocap.ros.graph import (
    ISOLATED_DOMAIN_IDS,
    REPO_ROOT,
    node_command,
    pick_domain_id,
    stereo_graph,
)


def test_graph_description_and_command_lines():
    specs = stereo_graph({'motion': 'arm_wave', 'loop': False}, record_topics=('/a', '/b'),
                         record_output='/tmp/x')
    labels = [spec.label for spec in specs]
    assert labels == ['recorder', 'solver', 'triangulator', 'tracker_left', 'tracker_right',
                      'source']
    left = node_command(specs[3])
    assert left[:3] == [sys.executable, '-m', 'stereo_mocap.nodes.lk_tracker']
    assert left[left.index('-r') + 1] == '__ns:=/stereo/left'
    source = node_command(specs[-1])
    assert 'motion:=arm_wave' in source and 'loop:=false' in source
    assert 'topics:=[/a,/b]' in node_command(specs[0])
    assert "prerender_cache_dir:=''" in node_command(stereo_graph({'prerender_cache_dir': ''})[-1])
    info = ('/stereo/left/camera_info', '/stereo/right/camera_info')
    recorded = stereo_graph(record_topics=info)
    assert recorded[-1].parameters['min_camera_info_subscribers'] == 3   # + the recorder
    assert stereo_graph()[-1].parameters['min_camera_info_subscribers'] == 2


def test_a_domain_picked_is_isolated_and_skips_one_a_participant_holds():
    assert all(0 < d < 102 or 215 <= d <= 232 for d in ISOLATED_DOMAIN_IDS)
    # The ID this seed draws first, then the same draw with that ID's second participant
    # port held (as a DDS participant of this host would hold it).
    first = pick_domain_id(random.Random(7))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(('127.0.0.1', 7410 + 250 * first + 2))
        second = pick_domain_id(random.Random(7))
    assert first in ISOLATED_DOMAIN_IDS and second in ISOLATED_DOMAIN_IDS
    assert second != first


def test_two_demo_runs_lose_nothing_and_stop_without_a_traceback(tmp_path, monkeypatch,
                                                                 capsys):
    # The loop of make bench-demo-loop, short: every recorded topic complete in both runs (a
    # shortfall would be named with its cause), no node log with a traceback; the second run
    # reads the scene the first rendered from the cache.
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)   # the demo picks a private domain
    results_file = tmp_path / 'demo_loop.md'
    results_file.write_text('# an older report\n\n## Notes (written after the run)\n\n- kept\n')
    code = bench_demo_loop.main(['--runs', '2', '--out', str(tmp_path / 'runs'),
                                 '--results', str(results_file), '--duration', '2',
                                 '--fps', '10', '--cache', str(tmp_path / 'cache')])
    out = capsys.readouterr().out
    assert code == 0, out + results_file.read_text()
    assert '**2 of 2 runs without shortfall** (0 short topics in all); 0 runs with a ' \
        'traceback' in results_file.read_text()
    assert re.search(r'load average \d+\.\d at the start, \d+\.\d at the end',
                     results_file.read_text())
    # The tables are remade, the hand-written notes kept.
    assert 'an older report' not in results_file.read_text()
    assert results_file.read_text().endswith('\n\n## Notes (written after the run)\n\n- kept\n')
    first, second = ((tmp_path / 'runs' / f'run-{n:02d}.txt').read_text() for n in (1, 2))
    assert 'Scene cached in' in first and 'Scene read from the cache' in second, second
    assert 'frames delivered (100 %)' in second or 'frames delivered (9' in second, second
    assert 'latency p50' in second and ' p95 ' in second
    run_dirs = sorted(path for path in (tmp_path / 'runs').iterdir() if path.is_dir())
    assert len(run_dirs) == 2
    for run_dir in run_dirs:
        with BagReader(run_dir / 'bag') as bag:
            counts = bag.message_counts()
        assert counts.get('/skeleton/joint_states', 0) >= 18, counts
        assert counts['/ground_truth/points'] == counts['/stereo/left/camera_info'] == 20
        assert 'scene read from the cache' in (run_dir / 'logs' / 'source.log').read_text()


def test_ctrl_c_stops_the_demo_in_order_and_the_bag_keeps_what_was_sent(tmp_path):
    # A terminal's Ctrl-C reaches the demo alone (the nodes have their own process group):
    # it stops the graph in order, says it was interrupted (exit 1), and the bag holds every
    # pair the source sent; no node log has a traceback.
    env = {key: value for key, value in os.environ.items() if key != 'ROS_DOMAIN_ID'}
    output = tmp_path / 'demo.out'
    with open(output, 'wb') as out:
        # A process group as a terminal's foreground job, SIGINT as a terminal leaves it (a
        # background job of a script would ignore it).
        demo_process = subprocess.Popen(
            [sys.executable, '-m', 'stereo_mocap.cli.demo', '--duration', '8', '--fps', '10',
             '--out', str(tmp_path / 'runs'), '--cache', str(tmp_path / 'cache')],
            cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, process_group=0,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 90.0
        while not re.search(r'\s[1-9]\d* joint states', output.read_text(errors='replace')):
            assert demo_process.poll() is None and time.monotonic() < deadline, \
                output.read_text(errors='replace')
            time.sleep(0.2)
        os.killpg(demo_process.pid, signal.SIGINT)   # Ctrl-C: the whole foreground group
        code = demo_process.wait(timeout=60.0)
    finally:
        if demo_process.poll() is None:
            demo_process.kill()
            demo_process.wait(timeout=10.0)
    text = output.read_text(errors='replace')
    assert code == 1 and 'Interrupted: ' in text, text
    codes = re.search(r'Node exit codes: (\{.*\})', text).group(1)
    assert set(ast.literal_eval(codes).values()) == {0}, text
    assert 'Tracebacks in' not in text and 'The bag is short' not in text, text
    sent = re.search(r'/stereo/left/camera_info (\d+)/(\d+)', text)
    assert sent and sent.group(1) == sent.group(2) and int(sent.group(2)) < 80, text


def test_a_short_topic_is_named_with_its_cause(tmp_path, capsys):
    # What the demo makes of the bag, the source's count and the recorder's log: published
    # before the recorder was matched, sent after it stopped, none received.
    from sensor_msgs.msg import JointState

    from stereo_mocap.ros.bag_io import BagWriter

    topics = ('/stereo/left/camera_info', '/stereo/right/camera_info', '/skeleton/joint_states',
              '/ground_truth/points')
    with BagWriter(tmp_path / 'bag') as bag:
        for topic, count in zip(topics[:3], (8, 7, 5), strict=True):
            bag.add_topic(topic, JointState)
            for k in range(count):
                bag.write(topic, JointState(), k + 1)
    recorder_log = ('bag closed: 20 messages (/stereo/left/camera_info: 8 (sequence 3-10), '
                    '/stereo/right/camera_info: 7 (sequence 1-7), /skeleton/joint_states: 5 '
                    '(sequence 1-5))\n'
                    '[WARN] shortfall: /stereo/left/camera_info: 2 published before the '
                    'subscription was matched (sequence 1-2)\n')
    recorded, short = demo._report_recording(tmp_path / 'bag', topics,
                                             '[INFO] 10 stereo pairs published', recorder_log, 5)
    assert recorded == {'/stereo/left/camera_info': (8, 10), '/stereo/right/camera_info': (7, 10),
                        '/skeleton/joint_states': (5, 5), '/ground_truth/points': (0, 10)}
    assert short == {
        '/stereo/left/camera_info': '2 published before the subscription was matched '
                                    '(sequence 1-2)',
        '/stereo/right/camera_info': '3 sent after the last one received (sequence 8-10): '
                                     'the recorder stopped first',
        '/ground_truth/points': 'none received (so no sequence number says whether the '
                                'recorder was matched late or lost them all)'}
    assert 'The bag is short: /stereo/left/camera_info: 2 published' in capsys.readouterr().out


def test_a_full_disk_is_the_cause_of_the_short_topics_and_fails_the_run(tmp_path, capsys):
    from sensor_msgs.msg import JointState

    from stereo_mocap.ros.bag_io import BagWriter

    with BagWriter(tmp_path / 'bag') as bag:
        bag.add_topic('/skeleton/joint_states', JointState)
        for k in range(3):
            bag.write('/skeleton/joint_states', JointState(), k + 1)
    error = (f'bag {tmp_path / "bag"}: disk full (No space left on device): recording stopped '
             f'after 3 messages; the bag is closed with them, readable. Free some space, then '
             f'record again into a new output')
    recorder_log = (f'[ERROR] [1797756532.456137099] [recorder]: {error}\n'
                    f'[INFO] [1797756532.548153886] [recorder]: bag closed: 3 messages '
                    f'(/skeleton/joint_states: 3 (sequence 1-3))\n')
    _, short = demo._report_recording(tmp_path / 'bag', ('/skeleton/joint_states',),
                                      '[INFO] 10 stereo pairs published', recorder_log, 10)
    assert short == {'/skeleton/joint_states': 'the recorder stopped at a full disk (its ERROR '
                                               'line)'}
    assert demo._failed_nodes({'source': 0, 'recorder': 1, 'solver': None},
                              {'recorder': recorder_log}) == [
        f'Failed: recorder exited 1: {error}', 'Failed: solver did not stop']


def _scene_bag(path: Path, frames: int = 20, fps: float = 10.0,
               order: list[int] | None = None) -> Path:
    """A bag of the synthetic walk's stereo pairs on the topics the source replays.

    ``order``: the frames in the order they are recorded (each at the next log time, with
    its own header stamp), to record pairs late or twice; default every frame once.
    """
    from sensor_msgs.msg import CameraInfo, Image

    from stereo_mocap.core.geometry.camera_info_yaml import stereo_camera_infos
    from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene
    from stereo_mocap.ros import conversions
    from stereo_mocap.ros.bag_io import BagWriter

    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=frames / fps, fps=fps))
    infos = stereo_camera_infos(scene.rig)
    with BagWriter(path) as bag:
        for side in ('left', 'right'):
            bag.add_topic(f'/stereo/{side}/camera_info', CameraInfo)
            bag.add_topic(f'/stereo/{side}/image_raw', Image)
        for slot, k in enumerate(range(frames) if order is None else order):
            stamp = 1_700_000_000_000_000_000 + round(k * 1e9 / fps)
            log_time = 1_700_000_000_000_000_000 + round(slot * 1e9 / fps)
            frame = scene.frame(k)
            for side, info, pixels in (('left', infos[0], frame.left_image),
                                       ('right', infos[1], frame.right_image)):
                frame_id = f'{side}_camera_optical_frame'
                bag.write(f'/stereo/{side}/camera_info',
                          conversions.camera_info_to_msg(info, stamp, frame_id), log_time)
                bag.write(f'/stereo/{side}/image_raw',
                          conversions.array_to_image(pixels, 'mono8', stamp, frame_id),
                          log_time)
    return path


def test_demo_replays_a_bag_through_the_graph(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    bag_path = _scene_bag(tmp_path / 'recorded')
    code = demo.main(['--bag', str(bag_path), '--out', str(tmp_path / 'runs')])
    out = capsys.readouterr().out
    assert code == 0, out
    assert '20 of 20 frames delivered (100 %)' in out, out
    assert 'mean joint error n/a' in out, out
    (replay_dir,) = (tmp_path / 'runs').iterdir()
    assert replay_dir.name.endswith('-replay-recorded')
    with BagReader(replay_dir / 'bag') as bag:
        replayed = bag.message_counts()
    assert replayed.get('/skeleton/joint_states', 0) == 20, replayed
    assert '/ground_truth/points' not in replayed, replayed


def test_a_late_and_a_duplicated_pair_are_dropped_and_the_outputs_stay_monotonic(
        tmp_path, monkeypatch, capsys):
    # Pairs 11 and 10 swapped (10 arrives late) and 15 sent twice: both are dropped by the
    # trackers (counted, logged), nothing resets, and the joint states' stamps only grow.
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    order = list(range(10)) + [11, 10] + list(range(12, 16)) + [15] + list(range(16, 20))
    bag_path = _scene_bag(tmp_path / 'shuffled', order=order)
    code = demo.main(['--bag', str(bag_path), '--out', str(tmp_path / 'runs')])
    out = capsys.readouterr().out
    assert code == 0, out
    (replay_dir,) = (tmp_path / 'runs').iterdir()
    with BagReader(replay_dir / 'bag') as bag:
        stamps = [msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                  for _, _, msg in bag.messages(['/skeleton/joint_states'])]
    assert len(stamps) == 19 and all(b > a for a, b in itertools.pairwise(stamps)), stamps
    logs = ''.join(path.read_text() for path in replay_dir.rglob('*.log'))
    assert 'late or duplicate, dropped' in logs and 'jumped back' not in logs


def test_demo_refuses_a_missing_bag(tmp_path, capsys):
    code = demo.main(['--bag', str(tmp_path / 'no_such_bag'), '--out', str(tmp_path)])
    assert code == 2
    assert 'does not exist' in capsys.readouterr().err


def test_launch_file_builds_the_same_graph():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / 'launch' / 'stereo_mocap.launch.py'
    spec = importlib.util.spec_from_file_location('stereo_mocap_launch', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)          # no launch/launch_ros needed for this part
    nodes = module.node_arguments('/opt/params.yaml')
    assert [n['executable'] for n in nodes] == [s.executable for s in stereo_graph()]
    assert [n['namespace'] for n in nodes] == ['', '', '/stereo/left', '/stereo/right', '']
    assert all(n['parameters'][0] == '/opt/params.yaml' for n in nodes)
    assert callable(module.generate_launch_description)
