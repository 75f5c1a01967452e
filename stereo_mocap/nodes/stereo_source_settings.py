"""stereo_source's parameters: what each source reads, the start barrier, the frame ids.

One frozen dataclass of tunables (``core.tunables``), declared by
``nodes.parameters.declare_config``; the meanings are in ``stereo_source``'s module docstring
and the README. The scene's defaults are ``SceneConfig``'s.
"""

from dataclasses import dataclass

from stereo_mocap.core.body.skeleton import DEFAULT_BODY_HEIGHT_M
from stereo_mocap.core.scene.motions import MOTIONS
from stereo_mocap.core.scene.synthetic import SceneConfig
from stereo_mocap.core.tunables import tunable
from stereo_mocap.ros import conversions

SOURCES = ('synthetic', 'bag', 'camera', 'video', 'images')
#: The bag topics replayed by default: what the recorder records from this node.
DEFAULT_BAG_TOPICS = {
    'bag_left_image_topic': '/stereo/left/image_raw',
    'bag_right_image_topic': '/stereo/right/image_raw',
    'bag_left_info_topic': '/stereo/left/camera_info',
    'bag_right_info_topic': '/stereo/right/camera_info',
}
_SCENE = SceneConfig()


@dataclass(frozen=True)
class StereoSourceSettings:
    """Every stereo_source parameter, in the order the parameters file lists them."""

    source: str = tunable(
        'synthetic', 'image source: synthetic or bag or camera or video or images',
        choices=SOURCES)
    motion: str = tunable(
        _SCENE.motion, f'synthetic motion: one of {", ".join(sorted(MOTIONS))}')
    bvh_path: str = tunable('', 'a BVH file to play instead of the motion ("" for none)')
    duration_s: float = tunable(10.0, 'scene length', 's', 0.1, 3600.0)
    fps: float = tunable(
        _SCENE.fps, 'frame rate (synthetic; images: the rate the images were taken at)', 'fps',
        1.0, 240.0)
    seed: int = tunable(_SCENE.seed, 'seed of the motion variations and noise', '',
                        0, 2 ** 31 - 1)
    noise_sigma: float = tunable(_SCENE.render.noise_sigma,
                                 'additive Gaussian pixel noise, grey levels', '', 0.0, 100.0)
    blur_sigma_px: float = tunable(_SCENE.render.blur_sigma_px, 'Gaussian blur (defocus)', 'px',
                                   0.0, 20.0)
    body_height_m: float = tunable(DEFAULT_BODY_HEIGHT_M, "the synthetic person's height", 'm',
                                   0.3, 3.0)
    loop: bool = tunable(False, 'start the scene or bag again when it ends')
    prerender: bool = tunable(
        False, 'synthetic: render every frame before the scene starts, into the scene cache '
        '(disk: 0.6 MB a pair; a scene rendered before is read from it at once), and stamp '
        'each pair when it is published, so the scene holds real time and latency measures '
        'the graph; off: render on the fly, stamped on the scene clock, a warning when that '
        'falls behind')
    prerender_cache_dir: str = tunable(
        '', 'prerender: the scene cache folder ("": $STEREO_MOCAP_CACHE_DIR or '
        '~/.cache/stereo_mocap/scenes; "none": no cache, rendered into memory)')
    left_frame_id: str = tunable(
        'left_camera_optical_frame', 'frame_id of the left images and camera_info (all but bag)')
    right_frame_id: str = tunable(
        'right_camera_optical_frame',
        'frame_id of the right images and camera_info (all but bag)')
    world_frame: str = tunable('world', 'frame_id of the ground truth (z up)')
    bag_path: str = tunable('', 'source:=bag: the rosbag2 folder (MCAP or sqlite3) to replay')
    bag_left_image_topic: str = tunable(
        DEFAULT_BAG_TOPICS['bag_left_image_topic'],
        'source:=bag: the bag topic of the left images')
    bag_right_image_topic: str = tunable(
        DEFAULT_BAG_TOPICS['bag_right_image_topic'],
        'source:=bag: the bag topic of the right images')
    bag_left_info_topic: str = tunable(
        DEFAULT_BAG_TOPICS['bag_left_info_topic'],
        'source:=bag: the bag topic of the left camera_info')
    bag_right_info_topic: str = tunable(
        DEFAULT_BAG_TOPICS['bag_right_info_topic'],
        'source:=bag: the bag topic of the right camera_info')
    bag_rate: float = tunable(
        1.0, 'source:=bag: playback speed factor (2 = twice as fast)', '', 0.01, 100.0)
    clock_hz: float = tunable(
        100.0, 'source:=bag: /clock messages a second between pairs (0: only at each pair)',
        '', 0.0, 1000.0)
    left_camera_info_url: str = tunable(
        '', 'camera, video, images: the left camera_info YAML (file:///abs/path.yaml, '
        'package://<pkg>/<path> or a plain path; make calibrate writes it)')
    right_camera_info_url: str = tunable('', 'camera, video, images: the right camera_info YAML')
    side_by_side: bool = tunable(
        False, 'camera, video, images: one input whose frames hold the left image in their left '
        'half and the right in their right half (the left_* input; right_* unused)')
    colour: bool = tunable(
        False, 'camera, video, images: publish bgr8 colour images instead of mono8')
    camera_left_device: str = tunable(
        '0', 'source:=camera: the left camera, an index ("0") or a path (/dev/video0)')
    camera_right_device: str = tunable('1', 'source:=camera: the right camera, an index or a path')
    camera_width: int = tunable(
        0, 'source:=camera: frame width to ask for, px (0: the device default; the whole frame '
        'when side by side)', '', 0, 16384)
    camera_height: int = tunable(
        0, 'source:=camera: frame height to ask for, px (0: the device default)', '', 0, 16384)
    camera_fps: float = tunable(
        0.0, 'source:=camera: frame rate to ask for, frames per second (0: the device default)',
        '', 0.0, 1000.0)
    camera_exposure: float = tunable(
        -1.0, "source:=camera: manual exposure in the backend's units (V4L2: 100 us steps); "
        'negative: automatic', '', -1.0, 1000000.0)
    camera_gain: float = tunable(
        -1.0, "source:=camera: gain in the backend's units; negative: untouched",
        '', -1.0, 1000000.0)
    camera_fourcc: str = tunable(
        '', 'source:=camera: pixel format to ask for, e.g. MJPG ("" for the default)')
    pair_tolerance_s: float = tunable(
        0.0, 'source:=camera: largest stamp difference of a left and a right frame that pair, s '
        '(0: 0.45 of a frame period)', '', 0.0, 1.0)
    video_left_path: str = tunable('', 'source:=video: the left video file')
    video_right_path: str = tunable('', 'source:=video: the right video file')
    video_right_offset_frames: int = tunable(
        0, 'source:=video: right frame i + offset pairs with left frame i (positive: the right '
        'video started earlier)', '', -100000, 100000)
    start_s: float = tunable(
        0.0, 'source:=video, images: first frame played, s into the left input',
        '', 0.0, 1000000.0)
    end_s: float = tunable(
        0.0, 'source:=video, images: stop before the frame at this time, s (0: the end)',
        '', 0.0, 1000000.0)
    images_left: str = tunable(
        '', 'source:=images: the left images, a folder or a glob pattern ("left/*.png"), played '
        'in sorted order')
    images_right: str = tunable('', 'source:=images: the right images')
    rate: float = tunable(
        1.0, 'source:=video, images: playback speed factor (1 = real time)', '', 0.01, 100.0)
    wait_for_subscribers_s: float = tunable(
        30.0, 'longest wait for the start barrier (subscribers, wait_for_topics)',
        's', 0.0, 3600.0)
    min_image_subscribers: int = tunable(
        1, 'subscribers each image_raw topic needs before the scene starts', '', 0, 100)
    min_camera_info_subscribers: int = tunable(
        1, 'subscribers each camera_info topic needs before the scene starts (2 in the graph: '
        'the tracker and the triangulator)', '', 0, 100)
    start_delay_s: float = tunable(
        0.5, 'pause after the barrier is met, for discovery between the other nodes to settle',
        's', 0.0, 60.0)
    publish_ground_truth: bool = tunable(
        True, 'publish ground_truth/points and ground_truth/joint_states (synthetic)')
    publish_compressed: bool = tunable(
        False, 'also publish each image compressed on stereo/{left,right}/image_raw/compressed '
        '(sensor_msgs/CompressedImage; all but bag, which replays what it holds)')
    compressed_format: str = tunable(
        'jpeg', 'publish_compressed: jpeg or png', choices=conversions.COMPRESSED_FORMATS)
    jpeg_quality: int = tunable(
        90, "publish_compressed with jpeg: JPEG quality (90: image_transport's default)",
        '', 1, 100)
    wait_for_topics: tuple[str, ...] = tunable(
        (), 'start barrier on other links of the graph: "<topic> <min publishers> <min '
        'subscribers>" entries (unset: none)', item_type=str)
