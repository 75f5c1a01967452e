"""stereo_source's camera, video and images inputs: the core capture code and the node.

Frames are generated here: small MJPG .avi videos and PNG folders whose frame ``i`` is a
flat grey of level ``LEVEL_STEP * (i + base)``, so every image says which frame it is (MJPG
moves a flat level by a grey level or two, far less than the step). No camera exists in CI:
the camera path (``LiveStereoCapture``: a thread per reader, host-clock stamps at grab,
``StampPairer`` pairing) runs on video files opened as the devices, through the very code a
device uses; only the pacing differs (a file is paced at its fps, a camera paces itself).

Node tests start ``stereo_source`` as a real process over DDS (own ``ROS_DOMAIN_ID``,
localhost discovery, ROS logs in ``tmp_path``), watch its four topics from a private
context, bound every wait and always stop the process.
"""

import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, Image

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera_info_yaml import read_camera_info, write_stereo_calibration
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.io import capture
from stereo_mocap.ros import conversions
from stereo_mocap.ros.graph import (
    REPO_ROOT,
    GraphProcesses,
    NodeSpec,
    local_ros_environment,
    pick_domain_id,
)

WIDTH, HEIGHT, FPS = 64, 48, 20.0
LEVEL_STEP = 10          # grey levels between consecutive frames' flat images
NODE_TIMEOUT_S = 30.0


def level(image: np.ndarray) -> int:
    """The frame number a generated image encodes."""
    return round(float(np.mean(image)) / LEVEL_STEP)


def write_video(path: Path, frames: int, base: int = 0, size=(WIDTH, HEIGHT),
                halves: tuple[int, int] | None = None) -> Path:
    """An MJPG .avi at FPS; frame i is grey level (i + base) * LEVEL_STEP.

    ``halves``: a side-by-side video instead, left half at base ``halves[0]``, right half at
    ``halves[1]`` (``size`` is then the whole frame).
    """
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'MJPG'), FPS, size)
    assert writer.isOpened()
    for i in range(frames):
        frame = np.empty((size[1], size[0], 3), np.uint8)
        if halves is None:
            frame[:] = (i + base) * LEVEL_STEP
        else:
            frame[:, :size[0] // 2] = (i + halves[0]) * LEVEL_STEP
            frame[:, size[0] // 2:] = (i + halves[1]) * LEVEL_STEP
        writer.write(frame)
    writer.release()
    return path


def write_images(folder: Path, frames: int, base: int = 0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        cv2.imwrite(str(folder / f'{i:04d}.png'),
                    np.full((HEIGHT, WIDTH), (i + base) * LEVEL_STEP, np.uint8))
    return folder


def write_calibration(folder: Path, width: int = WIDTH, height: int = HEIGHT,
                      right_distortion=None) -> tuple[Path, Path]:
    """The YAML pair of a parallel rig; the right camera with ``right_distortion`` if given
    (5 plumb_bob or 8 rational_polynomial coefficients)."""
    rig = StereoRig.parallel(width, height, 50.0, 0.3)
    if right_distortion is not None:
        rig = dataclasses.replace(rig, right=dataclasses.replace(
            rig.right, distortion=np.asarray(right_distortion, dtype=np.float64)))
    left, right = folder / 'left.yaml', folder / 'right.yaml'
    write_stereo_calibration(rig, left, right)
    return left, right


# ------------------------------------------------------------------------------ core



def _collect(live) -> list:
    """Start a live capture and take its pairs until its inputs end (at most 10 s)."""
    live.start()
    pairs = []
    deadline = time.monotonic() + 10.0
    try:
        while not live.ended and time.monotonic() < deadline:
            if (pair := live.get(timeout_s=0.2)) is not None:
                pairs.append(pair)
    finally:
        live.stop()
    return pairs

def test_playback_offset_start_end_and_stamps_from_frame_count(tmp_path):
    left = capture.VideoCaptureReader(str(write_video(tmp_path / 'l.avi', 12)), what='left')
    right = capture.VideoCaptureReader(str(write_video(tmp_path / 'r.avi', 12, base=8)),
                                       what='right')
    # Right frame i + 2 pairs with left frame i; left frames from 0.1 s (frame 2) to 0.4 s.
    pairs = capture.PlaybackPairs(left, right, config=capture.PlaybackConfig(
        right_offset_frames=2, start_s=0.1, end_s=0.4))
    frames = list(pairs)
    pairs.close()
    assert [f.left_index for f in frames] == [2, 3, 4, 5, 6, 7]
    assert [f.right_index for f in frames] == [4, 5, 6, 7, 8, 9]
    assert [level(f.left) for f in frames] == [2, 3, 4, 5, 6, 7]
    assert [level(f.right) for f in frames] == [12, 13, 14, 15, 16, 17]   # base 8 + index
    assert [f.stamp_offset_ns for f in frames] == [i * 50_000_000 for i in range(6)]
    assert all(f.left.shape == (HEIGHT, WIDTH) and f.left.dtype == np.uint8 for f in frames)

    # A negative offset: the left starts later; the right video's end bounds the pairs.
    left = capture.VideoCaptureReader(str(tmp_path / 'l.avi'), what='left')
    right = capture.VideoCaptureReader(str(write_video(tmp_path / 'r6.avi', 6)), what='right')
    pairs = capture.PlaybackPairs(left, right, config=capture.PlaybackConfig(
        right_offset_frames=-3))
    assert [(f.left_index, f.right_index) for f in pairs] == [(3, 0), (4, 1), (5, 2), (6, 3),
                                                              (7, 4), (8, 5)]
    pairs.close()


def test_playback_loops_with_stamps_that_keep_growing_and_colour(tmp_path):
    left = capture.VideoCaptureReader(str(write_video(tmp_path / 'l.avi', 4)), what='left')
    right = capture.VideoCaptureReader(str(write_video(tmp_path / 'r.avi', 4, base=1)),
                                       what='right')
    pairs = capture.PlaybackPairs(left, right, config=capture.PlaybackConfig(
        start_s=0.05, loop=True), colour=True)
    frames = []
    for frame in pairs:
        frames.append(frame)
        if len(frames) == 7:
            break
    pairs.close()
    assert [f.left_index for f in frames] == [1, 2, 3, 1, 2, 3, 1]
    assert [level(f.right) for f in frames] == [2, 3, 4, 2, 3, 4, 2]
    assert [f.number for f in frames] == list(range(7))
    assert np.all(np.diff([f.stamp_offset_ns for f in frames]) == 50_000_000)
    assert frames[0].left.shape == (HEIGHT, WIDTH, 3)


def test_side_by_side_video_splits_in_halves(tmp_path):
    path = write_video(tmp_path / 'sbs.avi', 3, size=(2 * WIDTH, HEIGHT), halves=(0, 5))
    pairs = capture.PlaybackPairs(capture.VideoCaptureReader(str(path), what='side by side'))
    frames = list(pairs)
    pairs.close()
    assert len(frames) == 3
    assert all(f.left.shape == f.right.shape == (HEIGHT, WIDTH) for f in frames)
    assert [(level(f.left), level(f.right)) for f in frames] == [(0, 5), (1, 6), (2, 7)]
    with pytest.raises(StereoMocapError, match='odd width 5'):
        capture.split_side_by_side(np.zeros((2, 5), np.uint8))


def test_image_folders_and_glob_patterns_with_an_fps(tmp_path):
    write_images(tmp_path / 'left', 5)
    write_images(tmp_path / 'right', 5, base=10)
    (tmp_path / 'left' / 'notes.txt').write_text('not an image')
    left = capture.ImageFilesReader(str(tmp_path / 'left'), fps=10.0, side='left')
    right = capture.ImageFilesReader(str(tmp_path / 'right' / '*.png'), fps=10.0, side='right')
    assert left.frame_count == right.frame_count == 5
    frames = list(capture.PlaybackPairs(left, right, fps=10.0, config=capture.PlaybackConfig(
        start_s=0.1, end_s=0.4)))
    assert [(level(f.left), level(f.right)) for f in frames] == [(1, 11), (2, 12), (3, 13)]
    assert [f.stamp_offset_ns for f in frames] == [0, 100_000_000, 200_000_000]
    with pytest.raises(StereoMocapError, match='no image files found'):
        capture.ImageFilesReader(str(tmp_path / 'right' / '*.jpg'), fps=10.0)
    with pytest.raises(StereoMocapError, match='not a folder nor a glob pattern'):
        capture.ImageFilesReader(str(tmp_path / 'missing'), fps=10.0)


def test_unopenable_inputs_and_bad_ranges_are_errors(tmp_path):
    with pytest.raises(StereoMocapError, match="left video '.*nothing.avi' cannot be opened"):
        capture.VideoCaptureReader(str(tmp_path / 'nothing.avi'), what='left video')
    with pytest.raises(StereoMocapError, match='must be after start_s'):
        capture.PlaybackConfig(start_s=2.0, end_s=1.0)
    video = capture.VideoCaptureReader(str(write_video(tmp_path / 'l.avi', 4)), what='left')
    with pytest.raises(StereoMocapError, match='no frame to play'):
        capture.PlaybackPairs(video, config=capture.PlaybackConfig(start_s=1.0))
    video.release()
    assert capture.parse_device('0') == 0 and capture.parse_device('/dev/video2') == \
        '/dev/video2'


def test_live_pairing_by_nearest_stamp_counts_the_unpaired_and_the_skipped():
    # Two free-running 50 fps cameras: the right one ~4 ms behind with +-1.5 ms jitter; the
    # right frame 5 is lost by its camera and the left frame 9 comes 16 ms late (12 ms from
    # its partner, beyond the 0.45-period tolerance of 9 ms): no pair is wrong.
    period = 20_000_000
    live = capture.LiveStereoCapture(None, None, config=capture.LiveCaptureConfig(
        tolerance_ns=capture.tolerance_for_fps(50.0), buffer_size=3, queue_size=100))
    rng = np.random.default_rng(3)
    t0 = 1_800_000_000_000_000_000
    events = []
    for i in range(12):
        left = t0 + i * period + (16_000_000 if i == 9 else 0)
        events.append((left, 'left', i))
        if i != 5:
            events.append((t0 + i * period + 4_000_000 + int(rng.integers(-1_500_000, 1_500_000)),
                           'right', i))
    for stamp, side, i in sorted(events):
        live.add(side, stamp, np.full((2, 2), i, np.uint8))
    pairs = []
    while (pair := live.get(timeout_s=0.0)) is not None:
        pairs.append(pair)
    assert [int(p.left[0, 0]) for p in pairs] == [0, 1, 2, 3, 4, 6, 7, 8, 10, 11]
    assert all(int(p.left[0, 0]) == int(p.right[0, 0]) for p in pairs)
    assert [p.stamp_ns for p in pairs] == [t0 + i * period for i in (0, 1, 2, 3, 4, 6, 7, 8,
                                                                        10, 11)]
    stats = live.stats()
    assert stats.pairs == 10 and stats.frames == {'left': 12, 'right': 11}
    # Left 5 (partner lost) and right 9 (its left late): given up once a newer pair formed.
    assert stats.unpaired == 3          # left 5, right 9, left 9
    assert stats.skipped == 2           # the stamps of pairs 5 and 9 are missing
    assert 'frames unpaired' in stats.summary()


def test_live_capture_reads_video_files_as_cameras_in_threads(tmp_path):
    left = capture.VideoCaptureReader(str(write_video(tmp_path / 'l.avi', 10)), what='left')
    right = capture.VideoCaptureReader(str(write_video(tmp_path / 'r.avi', 10, base=10)),
                                       what='right')
    live = capture.LiveStereoCapture(left, right, config=capture.LiveCaptureConfig(
        tolerance_ns=capture.tolerance_for_fps(FPS), queue_size=20))
    before = time.time_ns()
    pairs = _collect(live)
    after = time.time_ns()
    # Each pair holds the same frame index from both files, stamped on the host clock. A
    # thread the shared CPU delays by more than the tolerance (22 ms) leaves a frame
    # unpaired, never pairs wrong ones: hence "at least 8" and every pair consistent.
    levels = [(level(p.left), level(p.right)) for p in pairs]
    assert len(levels) >= 8 and all(right == left + 10 for left, right in levels), levels
    assert [left for left, _ in levels] == sorted({left for left, _ in levels})
    stamps = np.array([p.stamp_ns for p in pairs])
    assert np.all((stamps > before) & (stamps < after))
    gaps_s = np.diff(stamps) * 1e-9 / np.diff([left for left, _ in levels])
    assert abs(np.median(gaps_s) - 1 / FPS) < 0.01, gaps_s     # paced at the files' fps
    stats = live.stats()
    assert stats.pairs == len(pairs) and stats.dropped == 0
    assert stats.frames == {'left': 10, 'right': 10}
    assert stats.read_failures == {'left': 0, 'right': 0}      # a file's end is no failure

    # One side-by-side file as one camera: both halves carry the frame's stamp.
    sbs = write_video(tmp_path / 'sbs.avi', 4, size=(2 * WIDTH, HEIGHT), halves=(0, 3))
    live = capture.LiveStereoCapture(capture.VideoCaptureReader(str(sbs), what='sbs'),
                                     config=capture.LiveCaptureConfig(queue_size=10),
                                     pace_fps=40.0)
    pairs = _collect(live)
    # One frame, one stamp for both halves: they always pair, whatever the load.
    assert [(level(p.left), level(p.right)) for p in pairs] == [(i, i + 3) for i in range(4)]
    assert np.median(np.diff([p.stamp_ns for p in pairs])) * 1e-9 == pytest.approx(
        1 / 40.0, abs=0.01)


# ------------------------------------------------------------------------------ node


class _Watcher:
    """Images and camera_info of the source's four topics, by stamp, in a private context."""

    def __init__(self, domain_id: int):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('inputs_watcher', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, dict[int, object]] = {}
        self.subscriptions = []
        for side in ('left', 'right'):
            for kind, cls in (('image_raw', Image), ('camera_info', CameraInfo)):
                key = f'{side}/{kind}'
                self.received[key] = {}
                self.subscriptions.append(self.node.create_subscription(
                    cls, f'/stereo/{key}', self._store(key), QoSProfile(depth=100)))

    def _store(self, key: str):
        def store(msg) -> None:
            self.received[key][conversions.stamp_to_ns(msg.header.stamp)] = msg
        return store

    def spin_until(self, source: GraphProcesses, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            if source.exited():
                self.executor.spin_once(timeout_sec=0.2)   # what is still in flight
                return done()
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _run_source(tmp_path: Path, parameters: dict, expected: int, finished: str) -> dict:
    """Run stereo_source with ``parameters`` until ``expected`` pairs came and it logged
    ``finished``; returns what the watcher received."""
    domain = pick_domain_id()
    env = local_ros_environment(tmp_path / 'log', domain)
    watcher = _Watcher(domain)
    spec = NodeSpec('source', 'stereo_source', parameters={
        'min_image_subscribers': 1, 'min_camera_info_subscribers': 1, 'start_delay_s': 0.3,
        'wait_for_subscribers_s': NODE_TIMEOUT_S, **parameters})
    # Not the graph's params file: its wait_for_topics would wait for the trackers.
    params = tmp_path / 'params.yaml'
    params.write_text('/**/stereo_source:\n  ros__parameters:\n    log_throttle_s: 2.0\n')
    source = GraphProcesses([spec], tmp_path / 'log', env, params_file=params)
    try:
        with source:
            done = watcher.spin_until(source, lambda: all(
                len(v) >= expected for v in watcher.received.values())
                and finished in source.log('source'), NODE_TIMEOUT_S)
            assert done, (f'{ {k: len(v) for k, v in watcher.received.items()} } of '
                          f'{expected}:\n{source.log("source")[-3000:]}')
            codes = source.stop()
        assert codes == {'source': 0}, source.log('source')[-3000:]
    finally:
        watcher.close()
    return watcher.received


def _check_pairs(received: dict, yaml_path: Path, expected: int, encoding: str = 'mono8',
                 period_ns: int | None = None) -> list[tuple[int, int]]:
    """Every pair: equal stamps on the four topics, the YAML's K and size; returns levels."""
    stamps = sorted(received['left/image_raw'])
    assert len(stamps) == expected
    for key in received:
        assert sorted(received[key]) == stamps, key
    k = read_camera_info(yaml_path).camera.camera_matrix
    levels = []
    for stamp in stamps:
        for side in ('left', 'right'):
            info, image = received[f'{side}/camera_info'][stamp], received[f'{side}/image_raw'][
                stamp]
            assert (info.width, info.height) == (image.width, image.height) == (WIDTH, HEIGHT)
            assert image.encoding == encoding
            assert info.header.frame_id == image.header.frame_id == \
                f'{side}_camera_optical_frame'
        np.testing.assert_array_equal(np.reshape(received['left/camera_info'][stamp].k,
                                                 (3, 3)), k)
        levels.append(tuple(level(conversions.image_to_array(received[f'{side}/image_raw'][
            stamp])) for side in ('left', 'right')))
    if period_ns is not None:
        assert np.all(np.diff(stamps) == period_ns), np.diff(stamps)
    return levels


def test_node_video_source_publishes_pairs_with_the_yaml_camera_info(tmp_path):
    # The right camera's YAML is rational_polynomial: its 8 coefficients are published.
    left_yaml, right_yaml = write_calibration(
        tmp_path, right_distortion=[0.2, 0.01, 8e-4, -6e-4, 0.002, 0.45, 0.06, 0.003])
    received = _run_source(tmp_path, {
        'source': 'video', 'video_left_path': str(write_video(tmp_path / 'l.avi', 10)),
        'video_right_path': str(write_video(tmp_path / 'r.avi', 10, base=10)),
        'video_right_offset_frames': 1, 'start_s': 0.1, 'rate': 2.0,
        'left_camera_info_url': f'file://{left_yaml}', 'right_camera_info_url': str(right_yaml),
    }, expected=7, finished='video finished: 7 stereo pairs')
    levels = _check_pairs(received, left_yaml, 7, period_ns=50_000_000)
    # left frames 2..8 with right frames 3..9 (base 10)
    assert levels == [(i, i + 11) for i in range(2, 9)]
    k_right = read_camera_info(right_yaml).camera.camera_matrix
    p_right = read_camera_info(right_yaml).projection
    info = next(iter(received['right/camera_info'].values()))
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), k_right)
    np.testing.assert_array_equal(np.reshape(info.p, (3, 4)), p_right)
    right = read_camera_info(right_yaml)
    assert info.distortion_model == right.camera.distortion_model == 'rational_polynomial'
    np.testing.assert_array_equal(info.d, right.camera.distortion)
    np.testing.assert_allclose(np.reshape(info.r, (3, 3)), right.rectification, atol=1e-15)


def test_node_images_source_in_colour(tmp_path):
    left_yaml, right_yaml = write_calibration(tmp_path)
    received = _run_source(tmp_path, {
        'source': 'images', 'images_left': str(write_images(tmp_path / 'left', 4)),
        'images_right': str(write_images(tmp_path / 'right', 4, base=5)) + '/*.png',
        'fps': 10.0, 'rate': 4.0, 'colour': True,
        'left_camera_info_url': f'file://{left_yaml}',
        'right_camera_info_url': f'file://{right_yaml}',
    }, expected=4, finished='images finished: 4 stereo pairs')
    assert _check_pairs(received, left_yaml, 4, encoding='bgr8', period_ns=100_000_000) == [
        (i, i + 5) for i in range(4)]


def test_node_camera_source_on_video_files_as_devices(tmp_path):
    # The camera path end to end: capture threads, host-clock stamps, StampPairer.
    left_yaml, right_yaml = write_calibration(tmp_path)
    before = time.time_ns()
    received = _run_source(tmp_path, {
        'source': 'camera', 'camera_left_device': str(write_video(tmp_path / 'l.avi', 10)),
        'camera_right_device': str(write_video(tmp_path / 'r.avi', 10, base=10)),
        'left_camera_info_url': f'file://{left_yaml}',
        'right_camera_info_url': f'file://{right_yaml}',
    }, expected=7, finished='camera finished:')
    # Frame 0 of each was read at start-up to check the size; the other 9 pair up by stamp
    # (a thread delayed beyond the tolerance by the shared CPU would leave one unpaired,
    # never pair the wrong frames).
    levels = _check_pairs(received, left_yaml, len(received['left/image_raw']))
    assert 7 <= len(levels) <= 9 and all(right == left + 10 for left, right in levels), levels
    assert [left for left, _ in levels] == sorted({left for left, _ in levels})
    assert levels[0][0] >= 1
    assert min(received['left/image_raw']) > before            # host-clock stamps, at capture


# ------------------------------------------------------------------------- start-up errors


def _source(context, **parameters):
    from stereo_mocap.nodes.stereo_source import StereoSource

    return StereoSource(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in parameters.items()])


def test_start_up_errors_name_the_problem_and_the_fix(context, tmp_path):
    left_yaml, right_yaml = write_calibration(tmp_path)
    urls = {'left_camera_info_url': str(left_yaml), 'right_camera_info_url': str(right_yaml)}
    video = str(write_video(tmp_path / 'l.avi', 3))
    for source in ('camera', 'video', 'images'):
        with pytest.raises(StereoMocapError, match=f'source:={source} needs the cameras\' '
                                                   'calibration: set left_camera_info_url.*'
                                                   'make calibrate'):
            _source(context, source=source)
    with pytest.raises(StereoMocapError, match='camera_info file not found'):
        _source(context, source='video', left_camera_info_url=f'file://{tmp_path}/no.yaml',
                right_camera_info_url=str(right_yaml))
    with pytest.raises(StereoMocapError, match='set video_right_path:=<video file> '
                                               r'\(or side_by_side:=true'):
        _source(context, source='video', video_left_path=video, **urls)
    with pytest.raises(StereoMocapError, match="video_right_path: right video '.*missing.avi' "
                                               'cannot be opened'):
        _source(context, source='video', video_left_path=video,
                video_right_path=str(tmp_path / 'missing.avi'), **urls)
    (tmp_path / 'big').mkdir()
    big_left, big_right = write_calibration(tmp_path / 'big', 640, 480)
    with pytest.raises(StereoMocapError, match=r'the left frames are 64x48 but .* is for '
                                               r'640x480'):
        _source(context, source='video', video_left_path=video, video_right_path=video,
                left_camera_info_url=str(big_left), right_camera_info_url=str(big_right))
    write_images(tmp_path / 'a', 3)
    write_images(tmp_path / 'b', 2)
    with pytest.raises(StereoMocapError, match=r'3 left images .* but 2 right images'):
        _source(context, source='images', images_left=str(tmp_path / 'a'),
                images_right=str(tmp_path / 'b'), **urls)
    with pytest.raises(StereoMocapError, match="left camera .* '/dev/video_none' cannot be "
                                               'opened: check that the camera is plugged in'):
        _source(context, source='camera', camera_left_device='/dev/video_none', **urls)
    with pytest.raises(StereoMocapError, match='is not one of synthetic, bag, camera, video, '
                                               'images'):
        _source(context, source='webcam')


@pytest.mark.parametrize('case', ['no_yaml', 'bad_video'])
def test_start_up_error_is_a_fatal_line_and_exit_status_1(tmp_path, case):
    left_yaml, right_yaml = write_calibration(tmp_path)
    parameters = ['source:=video', f'video_left_path:={tmp_path / "missing.avi"}',
                  f'video_right_path:={tmp_path / "missing.avi"}']
    expected = 'needs the cameras\' calibration'
    if case == 'bad_video':
        parameters += [f'left_camera_info_url:=file://{left_yaml}',
                       f'right_camera_info_url:=file://{right_yaml}']
        expected = 'cannot be opened'
    env = local_ros_environment(tmp_path / 'log', pick_domain_id())
    result = subprocess.run(
        [sys.executable, '-m', 'stereo_mocap.nodes.stereo_source', '--ros-args',
         *[arg for p in parameters for arg in ('-p', p)]],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert '[FATAL]' in output and expected in output, output
    assert 'Traceback' not in output, output
