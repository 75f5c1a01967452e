"""End to end, as a user would: two video files to /skeleton/joint_states (README walk-through).

The README's commands, run the same way (their ``main``s): ``make example-videos`` renders the
synthetic scene as two cameras' videos (a board for the calibration, a board on the floor, the
person; lossless FFV1), ``make calibrate`` calibrates the rig from the board videos,
``make calibrate ARGS="--world ..."`` finds its pose from the floor board, and ``make demo
ARGS="--video ... --calibration ... --world ..."`` runs the whole graph on the person's videos
(``stereo_source source:=video`` -> trackers -> triangulator -> solver) and records the bag.
The points in the bag must be within ``MAX_RATIO`` of the error the same decoded images give
through ``StereoPipeline`` with the true calibration and world pose, against the ground truth.

The demo takes its own ``ROS_DOMAIN_ID``, keeps DDS on localhost and writes the ROS logs under
the run folder in ``tmp_path``; its waits are bounded and it stops every node it started.
"""

import cv2
import numpy as np

from stereo_mocap.cli import calibrate, demo, example_videos
from stereo_mocap.core.pipeline import StereoPipeline
from stereo_mocap.core.scene.synthetic import SyntheticStereoScene
from stereo_mocap.ros.bag_io import BagReader
from stereo_mocap.ros.conversions import cloud_to_joints, stamp_to_ns

MAX_RATIO = 1.5
DURATION_S = 1.5     # of the person: 45 pairs at 30 fps


def _video_frames(path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    capture.release()
    return frames


def _mean_error_m(points: np.ndarray, truth: np.ndarray) -> float:
    """Mean joint distance (m) over the frames and joints reconstructed (NaN: not)."""
    distance = np.linalg.norm(points - truth, axis=2)
    return float(np.nanmean(distance))


def test_two_videos_to_joint_states_as_in_the_readme(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    videos, rig = tmp_path / 'example', tmp_path / 'rig'
    assert example_videos.main(['--out', str(videos), '--duration', str(DURATION_S),
                                '--board-poses', '14']) == 0
    assert calibrate.main(['--left-video', str(videos / 'calib_left.avi'), '--right-video',
                           str(videos / 'calib_right.avi'), '--cols', '9', '--rows', '6',
                           '--square', '0.04', '--min-views', '8', '--out', str(rig)]) == 0
    assert calibrate.main(['--world', '--left-video', str(videos / 'floor_left.avi'),
                           '--right-video', str(videos / 'floor_right.avi'), '--cols', '5',
                           '--rows', '8', '--square', '0.2', '--calibration', str(rig)]) == 0
    capsys.readouterr()
    code = demo.main(['--video', str(videos / 'left.avi'), str(videos / 'right.avi'),
                      '--calibration', str(rig), '--world', str(rig / 'world.yaml'),
                      '--rate', '0.5', '--out', str(tmp_path / 'runs')])
    out = capsys.readouterr().out
    assert code == 0, out
    (run,) = (tmp_path / 'runs').iterdir()
    logs = (run / 'logs' / 'triangulator.log').read_text()
    assert 'world frame from world_from_left_*' in logs, logs[-2000:]

    truth = np.load(videos / 'ground_truth.npz')
    frames = len(truth['joints_world'])
    with BagReader(run / 'bag') as bag:
        # Pair k's stamp: the k-th camera_info the source published (stamps on the frame grid).
        stamps = sorted({stamp_to_ns(msg.header.stamp) for _, _, msg in
                         bag.messages(['/stereo/left/camera_info'])})
        points = {stamp_to_ns(msg.header.stamp): cloud_to_joints(msg).points
                  for _, _, msg in bag.messages(['/skeleton/points'])}
    assert len(stamps) == frames and len(points) >= 0.9 * frames, (len(stamps), len(points))
    graph = np.full((frames, 16, 3), np.nan)
    for k, stamp in enumerate(stamps):
        if stamp in points:
            graph[k] = points[stamp]

    # The same decoded images through the pipeline with the true rig and world pose.
    scene = SyntheticStereoScene(example_videos.example_scene_config(duration_s=DURATION_S))
    pipeline = StereoPipeline(scene.rig, (truth['world_from_left'], truth['left_position']))
    reference = np.stack([
        pipeline.process(k / example_videos.VIDEO_FPS, left, right).reconstruction.points_world
        for k, (left, right) in enumerate(zip(_video_frames(videos / 'left.avi'),
                                              _video_frames(videos / 'right.avi'),
                                              strict=True))])
    graph_error = _mean_error_m(graph, truth['joints_world'])
    reference_error = _mean_error_m(reference, truth['joints_world'])
    print(f'\nend to end: mean joint error {1000 * graph_error:.1f} mm (calibrated from the '
          f'videos, graph) vs {1000 * reference_error:.1f} mm (true calibration, pipeline): '
          f'ratio {graph_error / reference_error:.2f}')
    assert graph_error <= MAX_RATIO * reference_error, (graph_error, reference_error)
