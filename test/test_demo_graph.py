"""The graph description and `make demo` (the live graph) end to end."""

import sys

from stereo_mocap.cli import demo
from stereo_mocap.ros.bag_io import BagReader
from stereo_mocap.ros.graph import node_command, stereo_graph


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
    info = ('/stereo/left/camera_info', '/stereo/right/camera_info')
    recorded = stereo_graph(record_topics=info)
    assert recorded[-1].parameters['min_camera_info_subscribers'] == 3   # + the recorder
    assert stereo_graph()[-1].parameters['min_camera_info_subscribers'] == 2


def test_demo_runs_the_live_graph_and_replays_its_bag(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)   # the demo picks a private domain
    live_out, replay_out = tmp_path / 'live', tmp_path / 'replay'
    code = demo.main(['--duration', '2', '--fps', '10', '--record-images',
                      '--out', str(live_out)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert 'frames delivered (100 %)' in out or 'frames delivered (9' in out, out
    (run_dir,) = live_out.iterdir()
    with BagReader(run_dir / 'bag') as bag:
        counts = bag.message_counts()
    assert counts.get('/skeleton/joint_states', 0) >= 18, counts
    assert counts.get('/ground_truth/points', 0) >= 18, counts
    pairs = min(counts.get('/stereo/left/image_raw', 0), counts.get('/stereo/right/image_raw', 0))
    assert pairs >= 18, counts

    # The recorded images through the same graph again: every recorded pair comes back.
    code = demo.main(['--bag', str(run_dir / 'bag'), '--out', str(replay_out)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f'{pairs} of {pairs} frames delivered (100 %)' in out, out
    assert 'mean joint error n/a' in out, out
    (replay_dir,) = replay_out.iterdir()
    assert replay_dir.name.endswith('-replay-bag')
    with BagReader(replay_dir / 'bag') as bag:
        replayed = bag.message_counts()
    assert replayed.get('/skeleton/joint_states', 0) == pairs, replayed
    assert '/ground_truth/points' not in replayed, replayed


def test_demo_refuses_a_missing_bag(tmp_path, capsys):
    code = demo.main(['--bag', str(tmp_path / 'no_such_bag'), '--out', str(tmp_path)])
    assert code == 2
    assert 'does not exist' in capsys.readouterr().err


def test_launch_file_builds_the_same_graph():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / 'launch' / 'stereo_mocap.launch.py'
    spec = importlib.util.spec_from_file_location('stereo_mocap_launch', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)          # no launch/launch_ros needed for this part
    nodes = module.node_arguments('/opt/params.yaml')
    assert [n['executable'] for n in nodes] == [s.executable for s in stereo_graph()]
    assert [n['namespace'] for n in nodes] == ['', '', '/stereo/left', '/stereo/right', '']
    assert all(n['parameters'][0] == '/opt/params.yaml' for n in nodes)
    assert callable(module.generate_launch_description)
