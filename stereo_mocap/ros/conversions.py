"""ROS messages to the core's arrays and back: the only module that knows both.

It replaces what this platform lacks (``cv_bridge``, ``sensor_msgs_py``) with small vectorised
helpers, and fixes the wire layout of every ``sensor_msgs/PointCloud2`` in the graph:

- **Stamps**: ``builtin_interfaces/Time`` <-> integer nanoseconds (exact) or float seconds.
- **Images**: ``sensor_msgs/Image`` <-> (H, W) / (H, W, 3) arrays for mono8 (alias 8UC1),
  bgr8, rgb8 and mono16 (alias 16UC1), honouring ``step`` (row padding) and ``is_bigendian``;
  ``sensor_msgs/CompressedImage`` (JPEG or PNG, as ``image_transport``'s ``compressed``
  transport carries them) decoded to mono8 and encoded from mono8 or bgr8.
- **Calibration**: ``sensor_msgs/CameraInfo`` <-> :class:`CameraInfo` (plumb_bob or
  rational_polynomial), and a
  :class:`StereoRig` from the two camera_info messages of a stereo pair.
- **Marker clouds**: the per-camera 2D joints and hints, and the triangulated 3D joints.
- **The person**: the person model's skeleton as ``std_msgs/String`` JSON (``/skeleton/person``).
- **Skeleton outputs**: ``sensor_msgs/JointState``, ``geometry_msgs/PoseStamped`` and a
  ``visualization_msgs/MarkerArray`` for RViz.

Wherever a function takes a ``stamp`` it accepts a ``builtin_interfaces/Time`` or an ``int``
of nanoseconds (never float seconds, which cannot hold a stamp exactly; use
:func:`seconds_to_stamp`). Every message after the image source carries the capture stamp of
its image pair.

PointCloud2 layouts
-------------------

All clouds are little-endian (``is_bigendian`` false; big-endian clouds are read too),
``height`` 1, ``width`` N points, ``row_step = point_step * width``, ``is_dense`` false (they
carry NaN), one ``count`` per field. Unpacking checks every field's name, offset, datatype and
count, the point step, the data length and the joint indices, and raises
:class:`CloudConversionError` naming what differs, so a cloud from another publisher or an
older layout fails loudly instead of being misread.

**joints_2d** (``{left,right}/joints_2d``, tracker -> triangulator), point_step 16, and
**joints_2d_hint** (``{left,right}/joints_2d_hint``, triangulator -> tracker), point_step 24
(the same fields, then ``vx``, ``vy``); ``frame_id`` the camera's optical frame; pixels in the
camera's raw (distorted) image:

| field   | offset | datatype    | unit / meaning                                         |
|---------|-------:|-------------|--------------------------------------------------------|
| `x`     | 0      | FLOAT32 (7) | pixels, column; NaN when the joint is LOST             |
| `y`     | 4      | FLOAT32 (7) | pixels, row; NaN when the joint is LOST                |
| `error` | 8      | FLOAT32 (7) | pixels, tracking error; NaN if not measured (hints)    |
| `joint` | 12     | UINT8 (2)   | index into JOINT_NAMES; 255 = an unclaimed blob        |
| `state` | 13     | UINT8 (2)   | TrackState: 0 LOST, 1 TRACKED, 2 PREDICTED             |
| (pad)   | 14     | 2 bytes     | zero                                                   |
| `vx`    | 16     | FLOAT32 (7) | hints only: pixels/s, image velocity along x (0: none) |
| `vy`    | 20     | FLOAT32 (7) | hints only: pixels/s, image velocity along y (0: none) |

One point per joint in ``JOINT_NAMES`` order (16 points), then, in joints_2d only, one point
per unclaimed blob (``joint`` 255, ``state`` 0, ``error`` NaN). In a hint, ``state`` TRACKED
is a label and PREDICTED a prediction (see ``MarkerHints``); the header stamp is the hint's
stamp (the pair it was computed from), and a tracker uses ``x + vx * (t - stamp)`` for its
image taken at ``t``.

**skeleton points** (``/skeleton/points``, triangulator -> solver), point_step 24, 16 points
in ``JOINT_NAMES`` order; ``frame_id`` the frame of x, y, z (e.g. ``world``):

| field                | offset | datatype    | unit / meaning                                 |
|----------------------|-------:|-------------|------------------------------------------------|
| `x`                  | 0      | FLOAT32 (7) | metres, in frame_id; NaN when LOST             |
| `y`                  | 4      | FLOAT32 (7) | metres, in frame_id; NaN when LOST             |
| `z`                  | 8      | FLOAT32 (7) | metres, in frame_id; NaN when LOST             |
| `reprojection_error` | 12     | FLOAT32 (7) | pixels, mean of 2 views; NaN: not triangulated |
| `epipolar_residual`  | 16     | FLOAT32 (7) | pixels, symmetric; NaN: not in both views      |
| `joint`              | 20     | UINT8 (2)   | index into JOINT_NAMES                         |
| `state`              | 21     | UINT8 (2)   | TrackState: 0 LOST, 1 TRACKED, 2 PREDICTED     |
| (pad)                | 22     | 2 bytes     | zero                                           |

Float32 keeps pixels to ~6e-5 px at 1000 px and metres to ~0.5 micrometre at 10 m.

The person (``/skeleton/person``, ``std_msgs/String``, latched)
---------------------------------------------------------------

A JSON object: ``joint_names`` (``JOINT_NAMES``), ``offsets`` (16 x 3 metres, each joint's
rest offset from its parent in the parent's frame, ``Skeleton.offsets``), ``pelvis_height``
(m), ``version`` (the person model's, increments when the skeleton changes), ``calibrated``
(the calibration is done and the skeleton held), ``model`` (``PERSON_MODEL``, always
'skeleton': the skeleton tracker's person model; the key is kept so the layout stays that of
earlier recordings, when a second model could own the skeleton; it is not read back) and
``stamp_ns`` (the pair after which it holds; null before the first). Floats are written with
Python's shortest round-trip repr, so the receiver gets the same float64 values.
"""

import array
import functools
import json
import math
import numbers
from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Point, PoseStamped
from sensor_msgs.msg import CameraInfo as CameraInfoMsg
from sensor_msgs.msg import CompressedImage, Image, JointState, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header, String
from visualization_msgs.msg import Marker, MarkerArray

from stereo_mocap.core.body.joint_angles import DOF_NAMES, SkeletonPose
from stereo_mocap.core.body.skeleton import JOINT_NAMES, NUM_JOINTS, SEGMENTS, Skeleton
from stereo_mocap.core.errors import CalibrationError, StereoMocapError
from stereo_mocap.core.geometry.camera import (
    DISTORTION_MODELS,
    DISTORTION_NAMES,
    PLUMB_BOB,
    PinholeCamera,
)
from stereo_mocap.core.geometry.camera_info_yaml import CameraInfo, stereo_rig_from_infos
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.sync import PersonSkeleton
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation

__all__ = [
    'BLOB_JOINT_INDEX', 'COMPRESSED_FORMATS', 'CloudConversionError', 'CloudField',
    'CloudLayout', 'GREY_SOURCE_ENCODINGS', 'ImageConversionError', 'JOINTS_2D_HINT_LAYOUT',
    'JOINTS_2D_LAYOUT', 'JOINT_STATE_NAMES', 'JointCloud', 'PersonConversionError',
    'SKELETON_POINTS_LAYOUT', 'SUPPORTED_ENCODINGS',
    'array_to_compressed', 'array_to_image', 'camera_info_from_msg', 'camera_info_to_msg',
    'cloud_to_hints',
    'cloud_to_joints', 'cloud_to_observation', 'compressed_format', 'compressed_to_array',
    'grey_image', 'hints_to_cloud', 'image_to_array',
    'joints_to_cloud', 'make_header', 'ns_to_stamp', 'observation_to_cloud', 'person_from_msg',
    'person_to_msg', 'pose_to_joint_state', 'pose_to_root_pose', 'seconds_to_stamp',
    'skeleton_markers', 'stamp_to_ns', 'stamp_to_seconds', 'stereo_rig_from_camera_infos',
]


class ImageConversionError(StereoMocapError):
    """A ``sensor_msgs/Image`` (or an array to publish as one) is malformed or unsupported.

    Attributes:
        cause: what is wrong, one word a node counts it under: 'encoding' (unsupported or
            unexpected), 'size' (zero, or not camera_info's), 'step' (shorter than a row),
            'truncated' (data shorter or longer than step * height), 'format' (a compressed
            format other than JPEG/PNG), 'not_image' (no data, or data not of its format),
            'decode' (the decoder could not read it), 'invalid' (anything else).
    """

    def __init__(self, message: str, cause: str = 'invalid'):
        super().__init__(message)
        self.cause = cause


class CloudConversionError(StereoMocapError):
    """A ``sensor_msgs/PointCloud2`` does not have the layout this package publishes."""


class PersonConversionError(StereoMocapError):
    """A ``/skeleton/person`` message is not the JSON this package publishes."""


# --------------------------------------------------------------------------------------------
# Stamps and headers
# --------------------------------------------------------------------------------------------

_NS_PER_S = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(2 ** 31), 2 ** 31 - 1


def stamp_to_ns(stamp: Time) -> int:
    """Nanoseconds since the epoch of a ``builtin_interfaces/Time`` (exact).

    Args:
        stamp: the message stamp (``sec`` int32, ``nanosec`` uint32 < 1e9).

    Returns:
        ``sec * 1e9 + nanosec`` as a Python int.

    Example:
        >>> stamp_to_ns(Time(sec=12, nanosec=5))
        12000000005
    """
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """A ``builtin_interfaces/Time`` from integer nanoseconds (exact; negatives floor).

    Args:
        ns: nanoseconds since the epoch.

    Returns:
        The stamp, ``nanosec`` in [0, 1e9).

    Raises:
        StereoMocapError: ``ns`` is not an integer, or its seconds do not fit an int32.

    Example:
        >>> ns_to_stamp(12000000005)
        builtin_interfaces.msg.Time(sec=12, nanosec=5)
    """
    if isinstance(ns, bool) or not isinstance(ns, numbers.Integral):
        raise StereoMocapError(
            f'stamp: expected integer nanoseconds, got {type(ns).__name__} {ns!r} '
            f'(use seconds_to_stamp for float seconds)')
    sec, nanosec = divmod(int(ns), _NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise StereoMocapError(f'stamp: {ns} ns is outside the int32 seconds range of Time')
    return Time(sec=sec, nanosec=nanosec)


def stamp_to_seconds(stamp: Time) -> float:
    """Seconds since the epoch of a ``builtin_interfaces/Time`` (float64, ~0.2 us today)."""
    return int(stamp.sec) + int(stamp.nanosec) * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    """A ``builtin_interfaces/Time`` from float seconds, rounded to the nearest nanosecond.

    Raises:
        StereoMocapError: ``seconds`` is not finite or out of the int32 seconds range.
    """
    seconds = float(seconds)
    if not math.isfinite(seconds):
        raise StereoMocapError(f'stamp: expected finite seconds, got {seconds!r}')
    whole = math.floor(seconds)
    return ns_to_stamp(whole * _NS_PER_S + round((seconds - whole) * _NS_PER_S))


def make_header(stamp: Time | int, frame_id: str) -> Header:
    """A ``std_msgs/Header`` with a copy of ``stamp`` (Time or int nanoseconds) and a frame.

    Raises:
        StereoMocapError: ``stamp`` is neither, or ``frame_id`` is not a string.
    """
    if not isinstance(frame_id, str):
        raise StereoMocapError(f'frame_id: expected a string, got {frame_id!r}')
    return Header(stamp=_as_stamp(stamp), frame_id=frame_id)


def _as_stamp(stamp: Time | int) -> Time:
    if isinstance(stamp, Time):
        return Time(sec=stamp.sec, nanosec=stamp.nanosec)
    return ns_to_stamp(stamp)


def _duration(seconds: float) -> Duration:
    sec, nanosec = divmod(round(seconds * _NS_PER_S), _NS_PER_S)
    return Duration(sec=sec, nanosec=nanosec)


# --------------------------------------------------------------------------------------------
# Images (replacing cv_bridge)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Encoding:
    canonical: str
    channels: int
    bytes_per_channel: int


_ENCODINGS: dict[str, _Encoding] = {
    'mono8': _Encoding('mono8', 1, 1),
    '8UC1': _Encoding('mono8', 1, 1),
    'bgr8': _Encoding('bgr8', 3, 1),
    'rgb8': _Encoding('rgb8', 3, 1),
    'mono16': _Encoding('mono16', 1, 2),
    '16UC1': _Encoding('mono16', 1, 2),
}
SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_ENCODINGS)
_TO_GRAY = {'bgr8': cv2.COLOR_BGR2GRAY, 'rgb8': cv2.COLOR_RGB2GRAY}


def image_to_array(msg: Image, expected_encoding: str | Iterable[str] | None = None, *,
                   to_mono: bool = False, expected_size: tuple[int, int] | None = None,
                   copy: bool = False) -> np.ndarray:
    """Pixels of a ``sensor_msgs/Image`` as a numpy array, without per-pixel Python.

    Row padding (``step`` larger than a row) is dropped and 16-bit data is byte-swapped to
    the machine's order when ``is_bigendian`` differs from it.

    Args:
        msg: the image (mono8/8UC1, bgr8, rgb8 or mono16/16UC1).
        expected_encoding: if given, the encoding (or one of the encodings) the message must
            have; aliases match (``8UC1`` is ``mono8``, ``16UC1`` is ``mono16``).
        to_mono: convert bgr8/rgb8 to one mono8 channel (OpenCV's BT.601 luma, as
            cv_bridge does); mono images are returned unchanged.
        expected_size: (width, height) pixels the image must have, e.g. its camera_info's.
        copy: always return a new, writable array. Otherwise the result may share memory
            with ``msg.data`` (no row padding, machine byte order) and is then read-only.

    Returns:
        (H, W) uint8 for mono8 (and for colour with ``to_mono``); (H, W, 3) uint8 for bgr8 and
        rgb8, channels in the encoding's order (rgb8 stays RGB); (H, W) uint16 for mono16.
        C-contiguous, row 0 the top of the image.

    Raises:
        ImageConversionError: unknown or unexpected encoding, zero size, a size other than
            ``expected_size``, ``step`` shorter than a row, or ``len(data) != step * height``.
            The message names what was found and what was expected.

    Example:
        >>> msg = array_to_image(np.zeros((2, 3), np.uint8), 'mono8', 0, 'cam')
        >>> image_to_array(msg).shape
        (2, 3)
    """
    encoding = msg.encoding
    spec = _ENCODINGS.get(encoding)
    if spec is None:
        raise ImageConversionError(
            f'image encoding {encoding!r} is not supported; expected one of '
            f'{", ".join(SUPPORTED_ENCODINGS)}', cause='encoding')
    if expected_encoding is not None:
        wanted = ((expected_encoding,) if isinstance(expected_encoding, str)
                  else tuple(expected_encoding))
        if spec.canonical not in {_canonical_encoding(name) for name in wanted}:
            raise ImageConversionError(
                f'image encoding: expected {" or ".join(map(repr, wanted))}, got {encoding!r}',
                cause='encoding')
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    if width <= 0 or height <= 0:
        raise ImageConversionError(
            f'{encoding} image has zero size: width {width}, height {height}', cause='size')
    if expected_size is not None and (width, height) != tuple(expected_size):
        raise ImageConversionError(
            f'{encoding} image size: expected {expected_size[0]}x{expected_size[1]} '
            f'(camera_info), got {width}x{height}', cause='size')
    row_bytes = width * spec.channels * spec.bytes_per_channel
    if step < row_bytes:
        raise ImageConversionError(
            f'{encoding} image step: expected at least width * {spec.channels} channels * '
            f'{spec.bytes_per_channel} bytes = {row_bytes}, got {step}', cause='step')
    if len(msg.data) != step * height:
        raise ImageConversionError(
            f'{encoding} image data: expected step * height = {step} * {height} = '
            f'{step * height} bytes for {width}x{height}, got {len(msg.data)}',
            cause='truncated')

    if spec.bytes_per_channel == 1:
        dtype = np.dtype(np.uint8)
    else:
        dtype = np.dtype('>u2' if msg.is_bigendian else '<u2')
    shape = (height, width) if spec.channels == 1 else (height, width, spec.channels)
    strides = (step, spec.channels * dtype.itemsize, dtype.itemsize)[:len(shape)]
    # A strided view straight onto the message buffer: no copy yet.
    view = np.ndarray(shape, dtype=dtype, buffer=msg.data, strides=strides)
    if to_mono and spec.channels == 3:
        return cv2.cvtColor(np.ascontiguousarray(view), _TO_GRAY[spec.canonical])
    if not dtype.isnative:
        return view.astype(dtype.newbyteorder('='))
    if copy:
        return view.copy()
    if step != row_bytes:
        return np.ascontiguousarray(view)
    view.setflags(write=False)
    return view


#: The raw encodings read as grey images: mono8, and colour reduced to its luma.
GREY_SOURCE_ENCODINGS: tuple[str, ...] = ('mono8', 'bgr8', 'rgb8')


def grey_image(msg: Image | CompressedImage,
               expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """The (H, W) uint8 grey pixels of a camera image, raw or compressed.

    What the trackers and the calibration take: an ``Image`` in one of
    :data:`GREY_SOURCE_ENCODINGS` (colour through OpenCV's BT.601 luma), or a JPEG / PNG
    ``CompressedImage`` decoded to grey.

    Args:
        msg: the image.
        expected_size: (width, height) pixels it must have, e.g. its camera_info's.

    Raises:
        ImageConversionError: another encoding or format, or bad data (see
            :func:`image_to_array` and :func:`compressed_to_array`).
    """
    if isinstance(msg, CompressedImage):
        return compressed_to_array(msg, expected_size=expected_size)
    return image_to_array(msg, GREY_SOURCE_ENCODINGS, to_mono=True, expected_size=expected_size)


def _canonical_encoding(name: str) -> str:
    spec = _ENCODINGS.get(name)
    return name if spec is None else spec.canonical


def array_to_image(array_: np.ndarray, encoding: str, stamp: Time | int, frame_id: str, *,
                   out: Image | None = None) -> Image:
    """A ``sensor_msgs/Image`` from an array (one memory copy, no row padding).

    A fresh ~1 MB buffer per frame costs page faults (glibc returns large freed blocks to the
    kernel): a publisher can pass its previous message as ``out`` to copy into that buffer
    instead. rclpy's ``publish`` serialises synchronously, so this is safe once the previous
    message has been published, provided nothing else kept a reference to it.

    Args:
        array_: (H, W) or (H, W, 1) uint8 for mono8/8UC1; (H, W, 3) uint8 for bgr8/rgb8,
            channels already in the encoding's order; (H, W) uint16 for mono16/16UC1.
        encoding: the encoding to write (written as given, aliases included).
        stamp: capture stamp, ``builtin_interfaces/Time`` or int nanoseconds.
        frame_id: the camera's optical frame.
        out: a message to fill and return instead of a new one; its ``data`` buffer is
            reused when it has the right length (otherwise a new buffer is allocated).

    Returns:
        The image (``out`` if given), little-endian (``is_bigendian`` 0),
        ``step = W * channels * bytes``.

    Raises:
        ImageConversionError: unknown encoding, zero size, or a shape or dtype that does not
            match the encoding.
    """
    spec = _ENCODINGS.get(encoding)
    if spec is None:
        raise ImageConversionError(
            f'image encoding {encoding!r} is not supported; expected one of '
            f'{", ".join(SUPPORTED_ENCODINGS)}')
    pixels = np.asarray(array_)
    if spec.channels == 1 and pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    want_ndim = 2 if spec.channels == 1 else 3
    want_dtype = np.dtype(np.uint8 if spec.bytes_per_channel == 1 else np.uint16)
    if (pixels.ndim != want_ndim or (want_ndim == 3 and pixels.shape[2] != spec.channels)
            or pixels.dtype.kind != 'u' or pixels.dtype.itemsize != want_dtype.itemsize):
        want_shape = '(H, W)' if want_ndim == 2 else f'(H, W, {spec.channels})'
        raise ImageConversionError(
            f'{encoding} image: expected a {want_shape} {want_dtype} array, '
            f'got {pixels.shape} {pixels.dtype}')
    if pixels.size == 0:
        raise ImageConversionError(f'{encoding} image has zero size: shape {pixels.shape}')
    height, width = pixels.shape[:2]
    wire = np.ascontiguousarray(pixels, dtype=want_dtype.newbyteorder('<'))
    msg = Image() if out is None else out
    msg.header = make_header(stamp, frame_id)
    msg.height, msg.width = height, width
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = width * spec.channels * spec.bytes_per_channel
    if out is not None and len(out.data) == wire.nbytes:
        np.frombuffer(out.data, dtype=np.uint8)[:] = wire.reshape(-1).view(np.uint8)
    else:
        msg.data = _bytes_array(wire)
    return msg


def _bytes_array(contiguous: np.ndarray) -> array.array:
    # array.array('B') is what the message's data field stores; assigning one skips the
    # generated setter's per-element checks, and frombytes on a uint8 view is one memcpy.
    data = array.array('B')
    data.frombytes(contiguous.reshape(-1).view(np.uint8))
    return data


# --------------------------------------------------------------------------------------------
# Compressed images (image_transport's "compressed" transport, without image_transport)
# --------------------------------------------------------------------------------------------

#: The codecs a ``sensor_msgs/CompressedImage`` may carry here.
COMPRESSED_FORMATS: tuple[str, ...] = ('jpeg', 'png')
_FORMAT_ALIASES = {'jpeg': 'jpeg', 'jpg': 'jpeg', 'png': 'png'}
# The first bytes of each codec's files: a clear error for data that is neither, before
# OpenCV's decoder would only say "could not decode".
_MAGIC = {'jpeg': b'\xff\xd8', 'png': b'\x89PNG'}
_COMPRESSED_ENCODINGS = {2: 'mono8', 3: 'bgr8'}   # array ndim -> encoding written in format


def compressed_format(fmt: str) -> str:
    """The codec a ``CompressedImage.format`` names: 'jpeg', 'png' or '' (not said).

    Accepts the plain forms (``jpeg``, ``jpg``, ``png``, any case) and image_transport's
    ``"<encoding>; <codec> compressed <encoding>"`` (``"mono8; jpeg compressed mono8"``,
    ``"bgr8; png compressed bgr8"``). An empty format leaves the codec to the data.

    Raises:
        ImageConversionError: another codec, or ``compressedDepth`` (the depth transport:
            a 12-byte depth-quantisation header before a 16/32-bit PNG, not a camera image).
    """
    text = fmt.strip().lower()
    if not text:
        return ''
    if 'compresseddepth' in text:
        raise ImageConversionError(
            f'compressed image format {fmt!r} is the compressedDepth transport (depth '
            f'images), not a camera image; expected jpeg or png', cause='format')
    # "<encoding>; <codec> compressed <encoding>": the codec is the first word after ';'.
    words = text.split(';', 1)[-1].split()
    codec = _FORMAT_ALIASES.get(words[0]) if words else None
    if codec is None:
        raise ImageConversionError(
            f'compressed image format {fmt!r} is not supported; expected jpeg or png (e.g. '
            f'"jpeg", "mono8; jpeg compressed mono8")', cause='format')
    return codec


def compressed_to_array(msg: CompressedImage, *,
                        expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """The pixels of a JPEG or PNG ``sensor_msgs/CompressedImage`` as one mono8 channel.

    Decoded with ``cv2.imdecode`` straight to grey (``IMREAD_GRAYSCALE``: a colour image is
    reduced to its luma by the decoder, a 16-bit PNG scaled to 8 bits), as the tracker takes
    its raw images (``image_to_array(..., to_mono=True)``).

    Args:
        msg: the compressed image (``format`` as :func:`compressed_format` reads it).
        expected_size: (width, height) pixels the image must have, e.g. its camera_info's.

    Returns:
        (H, W) uint8, C-contiguous, writable, row 0 the top of the image.

    Raises:
        ImageConversionError: an unsupported format, no data, data that is not the format's
            (or not JPEG or PNG at all), data the decoder cannot read (corrupt or truncated),
            or a decoded size other than ``expected_size``. The message names what was found
            and what was expected.
    """
    codec = compressed_format(msg.format)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    name = f'compressed image (format {msg.format!r})' if msg.format else 'compressed image'
    if data.size == 0:
        raise ImageConversionError(f'{name} has no data (0 bytes)', cause='not_image')
    head = data[:4].tobytes()
    found = next((c for c, magic in _MAGIC.items() if head.startswith(magic)), None)
    if found is None:
        raise ImageConversionError(
            f'{name} data ({data.size} bytes) is neither JPEG nor PNG: it starts with '
            f'{head.hex(" ")} (JPEG starts ff d8, PNG 89 50 4e 47)', cause='not_image')
    if codec and found != codec:
        raise ImageConversionError(
            f'compressed image format says {codec} ({msg.format!r}) but the data is {found}',
            cause='not_image')
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if image is None or image.size == 0:
        raise ImageConversionError(
            f'{found} image data ({data.size} bytes) could not be decoded (corrupt or '
            f'truncated)', cause='decode')
    height, width = image.shape[:2]
    if expected_size is not None and (width, height) != tuple(expected_size):
        raise ImageConversionError(
            f'{found} image size: expected {expected_size[0]}x{expected_size[1]} '
            f'(camera_info), got {width}x{height}', cause='size')
    return image


def array_to_compressed(array_: np.ndarray, fmt: str, stamp: Time | int, frame_id: str,
                        quality: int = 90, *, png_level: int = 3) -> CompressedImage:
    """A JPEG or PNG ``sensor_msgs/CompressedImage`` from a mono8 or bgr8 array.

    The ``format`` written is image_transport's (``"mono8; jpeg compressed mono8"``,
    ``"bgr8; png compressed bgr8"``), so its subscribers and ``ros2 bag`` tools read it.

    Args:
        array_: (H, W) uint8 (mono8) or (H, W, 3) uint8 (bgr8, blue first).
        fmt: 'jpeg' (or 'jpg') or 'png'.
        stamp: capture stamp, ``builtin_interfaces/Time`` or int nanoseconds.
        frame_id: the camera's optical frame.
        quality: JPEG quality, 1-100 (90: image_transport's default); unused for PNG.
        png_level: PNG (zlib) compression level, 0-9 (3: image_transport's default);
            lossless at every level, higher is smaller and slower.

    Returns:
        The message (``data`` the encoded file's bytes).

    Raises:
        ImageConversionError: an unknown format, a quality or level out of range, or an
            array that is not (H, W) / (H, W, 3) uint8 of non-zero size.
    """
    codec = _FORMAT_ALIASES.get(str(fmt).strip().lower())
    if codec is None:
        raise ImageConversionError(
            f'compressed image format {fmt!r} is not supported; expected jpeg or png')
    pixels = np.asarray(array_)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    encoding = _COMPRESSED_ENCODINGS.get(pixels.ndim)
    if (encoding is None or pixels.dtype != np.uint8 or pixels.size == 0
            or (pixels.ndim == 3 and pixels.shape[2] != 3)):
        raise ImageConversionError(
            f'{codec} image: expected a (H, W) or (H, W, 3) uint8 array of non-zero size, '
            f'got {pixels.shape} {pixels.dtype}')
    if codec == 'jpeg':
        if not 1 <= int(quality) <= 100:
            raise ImageConversionError(f'JPEG quality {quality}: expected 1-100')
        ok, encoded = cv2.imencode('.jpg', pixels, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    else:
        if not 0 <= int(png_level) <= 9:
            raise ImageConversionError(f'PNG compression level {png_level}: expected 0-9')
        ok, encoded = cv2.imencode('.png', pixels, [cv2.IMWRITE_PNG_COMPRESSION,
                                                    int(png_level)])
    if not ok:   # not seen with uint8 input; OpenCV reports failure this way
        raise ImageConversionError(f'{codec} encoding of a {pixels.shape} image failed')
    msg = CompressedImage()
    msg.header = make_header(stamp, frame_id)
    msg.format = f'{encoding}; {codec} compressed {encoding}'
    msg.data = _bytes_array(encoded)
    return msg


# --------------------------------------------------------------------------------------------
# CameraInfo
# --------------------------------------------------------------------------------------------

# Structural zeros and ones of K and P, as written by calibration tools (see camera_info_yaml).
_STRUCTURE_ATOL = 1e-6
# Tolerance on R R^T - I; R is then snapped to the nearest rotation, as the YAML reader does.
_ROTATION_ATOL = 1e-5


def camera_info_to_msg(info: CameraInfo, stamp: Time | int, frame_id: str) -> CameraInfoMsg:
    """A ``sensor_msgs/CameraInfo`` (no binning, full-image ROI).

    Args:
        info: the camera (K, D, size) and its rectification R (3, 3) and projection P (3, 4).
        stamp: the stamp of the image this calibration goes with (Time or int nanoseconds).
        frame_id: the camera's optical frame.

    Returns:
        The message with ``width``, ``height``, the camera's ``distortion_model``
        ('plumb_bob', ``d`` (5), or 'rational_polynomial', ``d`` (8)), ``k`` (9), ``r`` (9)
        and ``p`` (12), row-major.
    """
    camera = info.camera
    msg = CameraInfoMsg()
    msg.header = make_header(stamp, frame_id)
    msg.width, msg.height = camera.width, camera.height
    msg.distortion_model = camera.distortion_model
    msg.d = [float(value) for value in camera.distortion]
    msg.k = np.asarray(camera.camera_matrix, dtype=np.float64).reshape(9)
    msg.r = np.asarray(info.rectification, dtype=np.float64).reshape(9)
    msg.p = np.asarray(info.projection, dtype=np.float64).reshape(12)
    return msg


def camera_info_from_msg(msg: CameraInfoMsg, name: str | None = None) -> CameraInfo:
    """Validate a ``sensor_msgs/CameraInfo`` and turn it into the core's :class:`CameraInfo`.

    Args:
        msg: the message; ``distortion_model`` 'plumb_bob' with 5 (or 0) coefficients,
            'rational_polynomial' with 8, or '' with all-zero (or no) coefficients. No
            binning (0 or 1) and no ROI cropping.
        name: the camera name; by default the message's ``frame_id`` (or 'camera').

    Returns:
        The camera (K (3, 3), D (5,) or (8,), pixels), R (3, 3) snapped to the nearest
        rotation, and
        P (3, 4).

    Raises:
        CalibrationError: zero size, wrong array length, non-finite numbers, a K or P without
            the pinhole structure (an uncalibrated all-zero K included), R not a rotation, an
            unsupported distortion model, binning or ROI. The message names the field.
    """
    where = f'camera_info (frame {msg.header.frame_id!r})'
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise CalibrationError(
            f'{where}: width, height: expected a positive image size, got {width}x{height}')
    d = _msg_vector(msg.d, 'd', None, where)
    model = msg.distortion_model
    if model in DISTORTION_MODELS:
        # An uncalibrated driver may send plumb_bob with no coefficients: no distortion.
        if d.size != DISTORTION_MODELS[model] and not (model == PLUMB_BOB and d.size == 0):
            raise CalibrationError(
                f'{where}: d: expected {DISTORTION_MODELS[model]} {model} coefficients '
                f'({", ".join(DISTORTION_NAMES[model])}), got {d.size}')
    elif model == '' and not np.any(d):
        d = np.zeros(0)
    else:
        raise CalibrationError(
            f'{where}: distortion_model: expected '
            f'{" or ".join(map(repr, DISTORTION_MODELS))}, got {model!r} with {d.size} '
            f'coefficients (fisheye / equidistant lenses are not supported)')
    k = _msg_vector(msg.k, 'k', 9, where).reshape(3, 3)
    r = _msg_vector(msg.r, 'r', 9, where).reshape(3, 3)
    p = _msg_vector(msg.p, 'p', 12, where).reshape(3, 4)
    _check_pinhole(k, 'k', "[fx, s, cx, 0, fy, cy, 0, 0, 1]", where)
    _check_pinhole(p[:, :3], 'p', "[fx', 0, cx', Tx, 0, fy', cy', Ty, 0, 0, 1, 0]", where)
    if abs(p[2, 3]) > _STRUCTURE_ATOL:
        raise CalibrationError(
            f'{where}: p: expected P[2, 3] = 0 (last row [0, 0, 1, 0]), got {p[2, 3]:g}')
    r = _checked_rotation(r, where)
    if msg.binning_x > 1 or msg.binning_y > 1:
        raise CalibrationError(
            f'{where}: binning_x, binning_y: expected 0 or 1 (binning is not supported), '
            f'got {msg.binning_x}, {msg.binning_y}')
    roi = msg.roi
    roi_full = (roi.x_offset == 0 and roi.y_offset == 0 and roi.width in (0, width)
                and roi.height in (0, height))
    if not roi_full:
        raise CalibrationError(
            f'{where}: roi: expected the full image (ROI is not supported), got offset '
            f'({roi.x_offset}, {roi.y_offset}) size {roi.width}x{roi.height}')
    name = name if name is not None else (msg.header.frame_id or 'camera')
    try:
        return CameraInfo(PinholeCamera(width, height, k, d, name=name), r, p)
    except CalibrationError as error:
        raise CalibrationError(f'{where}: {error}') from None


def stereo_rig_from_camera_infos(left_msg: CameraInfoMsg, right_msg: CameraInfoMsg) -> StereoRig:
    """The stereo rig (R, T) from the two camera_info messages of a rectified stereo pair.

    R and T come from the rectification matrices and the right projection P2 through
    ``StereoRig.from_rectification``; the left P must have ``Tx = Ty = 0`` and the right P
    ``Tx = -fx' * B`` with a baseline B > 0.

    Args:
        left_msg: the left camera's camera_info.
        right_msg: the right camera's camera_info.

    Returns:
        The rig, ``x_r = R @ x_l + T`` with T in metres; cameras named after their frame_id.

    Raises:
        CalibrationError: either message is invalid (see :func:`camera_info_from_msg`), the
            image sizes differ, the left P carries a translation or the right P no baseline.
    """
    return stereo_rig_from_infos(camera_info_from_msg(left_msg), camera_info_from_msg(right_msg),
                                 'left camera_info', 'right camera_info', 'width, height', 'p')


def _msg_vector(values, field: str, length: int | None, where: str) -> np.ndarray:
    out = np.asarray(values, dtype=np.float64).reshape(-1)
    if length is not None and out.size != length:
        raise CalibrationError(f'{where}: {field}: expected {length} numbers, got {out.size}')
    if not np.all(np.isfinite(out)):
        bad = int(np.flatnonzero(~np.isfinite(out))[0])
        raise CalibrationError(
            f'{where}: {field}: expected finite numbers, got {out[bad]} at index {bad}')
    return out


def _check_pinhole(k: np.ndarray, field: str, layout: str, where: str) -> None:
    structure = np.array([k[1, 0], k[2, 0], k[2, 1], k[2, 2] - 1.0])
    if np.any(np.abs(structure) > _STRUCTURE_ATOL) or k[0, 0] <= 0 or k[1, 1] <= 0:
        shown = ', '.join(f'{value:.6g}' for value in k.reshape(-1))
        raise CalibrationError(
            f'{where}: {field}: expected {layout} with focal lengths > 0, got [{shown}]'
            f'{" (uncalibrated camera?)" if not np.any(k) else ""}')


def _checked_rotation(r: np.ndarray, where: str) -> np.ndarray:
    error = float(np.abs(r @ r.T - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if error > _ROTATION_ATOL or det <= 0:
        raise CalibrationError(
            f'{where}: r: expected a rotation (R R^T = I within {_ROTATION_ATOL:g}, det +1), '
            f'got |R R^T - I| = {error:.3g}, det {det:.6g}')
    # Snap a rotation printed with few decimals (e.g. relayed from a YAML file) to the nearest
    # one, or composing two of them would fail StereoRig's orthonormality check.
    u, _, vt = np.linalg.svd(r)
    return u @ vt


# --------------------------------------------------------------------------------------------
# PointCloud2 packing (replacing sensor_msgs_py)
# --------------------------------------------------------------------------------------------

_DTYPE_CODES = {PointField.FLOAT32: 'f4', PointField.UINT8: 'u1'}
_DATATYPE_NAMES = {
    PointField.INT8: 'INT8', PointField.UINT8: 'UINT8', PointField.INT16: 'INT16',
    PointField.UINT16: 'UINT16', PointField.INT32: 'INT32', PointField.UINT32: 'UINT32',
    PointField.FLOAT32: 'FLOAT32', PointField.FLOAT64: 'FLOAT64',
}

BLOB_JOINT_INDEX = 255
"""``joint`` value of an unclaimed blob in a joints_2d cloud."""


@dataclass(frozen=True)
class CloudField:
    """One ``sensor_msgs/PointField`` of a fixed layout (count 1).

    Attributes:
        name: field name.
        offset: byte offset in the point.
        datatype: ``PointField`` datatype constant (FLOAT32 = 7, UINT8 = 2).
    """

    name: str
    offset: int
    datatype: int


@dataclass(frozen=True)
class CloudLayout:
    """A fixed PointCloud2 point layout.

    Attributes:
        name: what the cloud carries (used in error messages).
        fields: the fields, in offset order.
        point_step: bytes per point (fields plus trailing padding).
    """

    name: str
    fields: tuple[CloudField, ...]
    point_step: int

    def dtype(self, big_endian: bool = False) -> np.dtype:
        """The numpy structured dtype of one point (itemsize ``point_step``)."""
        return _layout_dtype(self, big_endian)

    def point_fields(self) -> list[PointField]:
        """Fresh ``PointField`` messages for this layout."""
        return [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=1)
                for f in self.fields]


@functools.cache
def _layout_dtype(layout: CloudLayout, big_endian: bool) -> np.dtype:
    # Built once per layout and byte order: building a structured dtype costs ~2 us, and every
    # cloud packed or unpacked needs one (dtypes are immutable, so sharing them is safe).
    order = '>' if big_endian else '<'
    return np.dtype({'names': [f.name for f in layout.fields],
                     'formats': [order + _DTYPE_CODES[f.datatype] for f in layout.fields],
                     'offsets': [f.offset for f in layout.fields],
                     'itemsize': layout.point_step})


JOINTS_2D_LAYOUT = CloudLayout('joints_2d', (
    CloudField('x', 0, PointField.FLOAT32),
    CloudField('y', 4, PointField.FLOAT32),
    CloudField('error', 8, PointField.FLOAT32),
    CloudField('joint', 12, PointField.UINT8),
    CloudField('state', 13, PointField.UINT8),
), point_step=16)
"""joints_2d: pixels x, y, error; joint index; TrackState (module doc)."""

JOINTS_2D_HINT_LAYOUT = CloudLayout('joints_2d_hint', JOINTS_2D_LAYOUT.fields + (
    CloudField('vx', 16, PointField.FLOAT32),
    CloudField('vy', 20, PointField.FLOAT32),
), point_step=24)
"""joints_2d_hint: the joints_2d fields, then the image velocity vx, vy, pixels/s."""

SKELETON_POINTS_LAYOUT = CloudLayout('skeleton points', (
    CloudField('x', 0, PointField.FLOAT32),
    CloudField('y', 4, PointField.FLOAT32),
    CloudField('z', 8, PointField.FLOAT32),
    CloudField('reprojection_error', 12, PointField.FLOAT32),
    CloudField('epipolar_residual', 16, PointField.FLOAT32),
    CloudField('joint', 20, PointField.UINT8),
    CloudField('state', 21, PointField.UINT8),
), point_step=24)
"""/skeleton/points: metres x, y, z; pixels reprojection_error, epipolar_residual; joint;
TrackState (module doc)."""

_LOST = int(TrackState.LOST)
_VALID_STATES = np.array(sorted(int(s) for s in TrackState), dtype=np.uint8)
# _IS_VALID_STATE[v]: whether uint8 v is a TrackState; indexing it checks the states of a cloud
# in ~1 us where np.isin takes ~13 us (4-5 times a frame per node).
_IS_VALID_STATE = np.isin(np.arange(256), _VALID_STATES)
_IS_VALID_STATE.setflags(write=False)


class JointCloud(NamedTuple):
    """The 16 triangulated joints of a /skeleton/points cloud (unpacks as a 4-tuple).

    Attributes:
        points: (16, 3) float64 metres in the cloud's frame_id; NaN where LOST.
        states: (16,) uint8 ``TrackState``.
        reprojection_error: (16,) float64 pixels, NaN if not triangulated.
        epipolar_residual: (16,) float64 pixels, NaN if not seen in both views.
    """

    points: np.ndarray
    states: np.ndarray
    reprojection_error: np.ndarray
    epipolar_residual: np.ndarray


def observation_to_cloud(obs: ViewObservation, stamp: Time | int, frame_id: str, *,
                         out: PointCloud2 | None = None) -> PointCloud2:
    """Pack one camera's tracked joints and unclaimed blobs (the joints_2d layout).

    Args:
        obs: positions (16, 2) pixels, states (16,), errors (16,) pixels, blobs (M, 2) pixels.
        stamp: capture stamp of the image (Time or int nanoseconds).
        frame_id: the camera's optical frame.
        out: a cloud this function returned before, to refill and return (see
            :func:`_pack_cloud`); None for a new message.

    Returns:
        16 + M points: the joints in ``JOINT_NAMES`` order (x, y NaN where LOST), then the
        blobs (``joint`` 255, ``state`` LOST, ``error`` NaN).

    Raises:
        CloudConversionError: a state is not a ``TrackState`` value.
    """
    blobs = obs.blobs
    points = np.zeros(NUM_JOINTS + blobs.shape[0], dtype=JOINTS_2D_LAYOUT.dtype())
    joints, rest = points[:NUM_JOINTS], points[NUM_JOINTS:]
    lost = obs.states == _LOST
    joints['x'] = np.where(lost, np.nan, obs.positions[:, 0])
    joints['y'] = np.where(lost, np.nan, obs.positions[:, 1])
    joints['error'] = obs.errors
    joints['joint'] = np.arange(NUM_JOINTS)
    joints['state'] = _checked_states(JOINTS_2D_LAYOUT, obs.states)
    rest['x'], rest['y'] = blobs[:, 0], blobs[:, 1]
    rest['error'] = np.nan
    rest['joint'] = BLOB_JOINT_INDEX
    rest['state'] = _LOST
    return _pack_cloud(JOINTS_2D_LAYOUT, points, stamp, frame_id, out)


def _joints_2d_pixels(msg: PointCloud2, layout: CloudLayout = JOINTS_2D_LAYOUT):
    """The joints of a joints_2d / joints_2d_hint cloud, in ``JOINT_NAMES`` order.

    Returns:
        (all points, the 16 joint rows, their states (16,), pixel positions (16, 2) NaN where
        LOST, the blob rows' indices).

    Raises:
        CloudConversionError: the layout, sizes, joint indices or states are wrong.
    """
    points = _unpack_cloud(layout, msg)
    order, blob_rows = _joint_rows(layout, points, allow_blobs=True)
    joints = points[order]
    states = _checked_states(layout, joints['state'])
    positions = np.stack([joints['x'], joints['y']], axis=1).astype(np.float64)
    positions[states == _LOST] = np.nan
    return points, joints, states, positions, blob_rows


def cloud_to_observation(msg: PointCloud2) -> ViewObservation:
    """Unpack a joints_2d cloud (see the module docstring for the layout).

    Args:
        msg: the cloud; the 16 joint points may come in any order, blobs anywhere.

    Returns:
        The observation, pixels in the camera's raw image; positions NaN where LOST.

    Raises:
        CloudConversionError: the layout, sizes, joint indices or states are wrong.
    """
    points, joints, states, positions, blob_rows = _joints_2d_pixels(msg)
    blobs = points[blob_rows]
    return ViewObservation(positions, states, joints['error'].astype(np.float64),
                           np.stack([blobs['x'], blobs['y']], axis=1).astype(np.float64))


def hints_to_cloud(hints: MarkerHints, stamp: Time | int, frame_id: str, *,
                   out: PointCloud2 | None = None) -> PointCloud2:
    """Pack the hints for one camera (the joints_2d_hint layout, 16 points, ``error`` NaN).

    Args:
        hints: positions (16, 2) pixels in that camera's raw image; states (16,);
            velocities (16, 2) pixels/s. Their ``stamp_s`` is not packed: the header
            carries ``stamp``.
        stamp: capture stamp of the frame the hints were computed from (the hints' stamp).
        frame_id: that camera's optical frame.
        out: a cloud this function returned before, to refill and return (see
            :func:`_pack_cloud`); None for a new message.

    Returns:
        16 points in ``JOINT_NAMES`` order; x, y NaN and vx, vy 0 where the state is LOST
        (no hint).

    Raises:
        CloudConversionError: a state is not a ``TrackState`` value.
    """
    points = np.zeros(NUM_JOINTS, dtype=JOINTS_2D_HINT_LAYOUT.dtype())
    lost = hints.states == _LOST
    points['x'] = np.where(lost, np.nan, hints.positions[:, 0])
    points['y'] = np.where(lost, np.nan, hints.positions[:, 1])
    points['error'] = np.nan
    points['joint'] = np.arange(NUM_JOINTS)
    points['state'] = _checked_states(JOINTS_2D_HINT_LAYOUT, hints.states)
    points['vx'] = np.where(lost, 0.0, hints.velocities[:, 0])
    points['vy'] = np.where(lost, 0.0, hints.velocities[:, 1])
    return _pack_cloud(JOINTS_2D_HINT_LAYOUT, points, stamp, frame_id, out)


def cloud_to_hints(msg: PointCloud2) -> MarkerHints:
    """Unpack a joints_2d_hint cloud; blob points (``joint`` 255), if any, are ignored.

    Returns:
        The hints, stamped with the header stamp (float seconds); velocities pixels/s (0
        where LOST or not finite).

    Raises:
        CloudConversionError: the layout, sizes, joint indices or states are wrong.
    """
    _, joints, states, positions, _ = _joints_2d_pixels(msg, JOINTS_2D_HINT_LAYOUT)
    velocities = np.stack([joints['vx'], joints['vy']], axis=1).astype(np.float64)
    velocities[states == _LOST] = 0.0
    return MarkerHints(positions, states, stamp_to_seconds(msg.header.stamp), velocities)


def joints_to_cloud(points: np.ndarray, states: np.ndarray, reprojection_error: np.ndarray,
                    epipolar_residual: np.ndarray, stamp: Time | int, frame_id: str, *,
                    out: PointCloud2 | None = None) -> PointCloud2:
    """Pack the 16 triangulated joints (the /skeleton/points layout).

    Args:
        points: (16, 3) metres in ``frame_id`` (e.g. ``ReconstructionResult.points_world``
            with frame 'world'); written as NaN where the state is LOST.
        states: (16,) ``TrackState`` values.
        reprojection_error: (16,) pixels, NaN where not triangulated.
        epipolar_residual: (16,) pixels, NaN where not seen in both views.
        stamp: capture stamp of the image pair.
        frame_id: the frame of ``points``.
        out: a cloud this function returned before, to refill and return (see
            :func:`_pack_cloud`); None for a new message.

    Returns:
        16 points in ``JOINT_NAMES`` order.

    Raises:
        CloudConversionError: an array has the wrong shape or a state is not a TrackState.
    """
    points = _shaped('points', points, (NUM_JOINTS, 3))
    states = _checked_states(SKELETON_POINTS_LAYOUT, _shaped('states', states, (NUM_JOINTS,)))
    packed = np.zeros(NUM_JOINTS, dtype=SKELETON_POINTS_LAYOUT.dtype())
    lost = states == _LOST
    for axis, name in enumerate('xyz'):
        packed[name] = np.where(lost, np.nan, points[:, axis])
    packed['reprojection_error'] = _shaped('reprojection_error', reprojection_error,
                                           (NUM_JOINTS,))
    packed['epipolar_residual'] = _shaped('epipolar_residual', epipolar_residual,
                                          (NUM_JOINTS,))
    packed['joint'] = np.arange(NUM_JOINTS)
    packed['state'] = states
    return _pack_cloud(SKELETON_POINTS_LAYOUT, packed, stamp, frame_id, out)


def cloud_to_joints(msg: PointCloud2) -> JointCloud:
    """Unpack a /skeleton/points cloud (exactly 16 points, any order).

    Returns:
        ``(points (16, 3) m, states (16,), reprojection_error (16,) px,
        epipolar_residual (16,) px)`` in ``JOINT_NAMES`` order, float64; points NaN where
        LOST; in the cloud's ``frame_id``.

    Raises:
        CloudConversionError: the layout, sizes, joint indices or states are wrong.
    """
    data = _unpack_cloud(SKELETON_POINTS_LAYOUT, msg)
    order, _ = _joint_rows(SKELETON_POINTS_LAYOUT, data, allow_blobs=False)
    joints = data[order]
    states = _checked_states(SKELETON_POINTS_LAYOUT, joints['state'])
    points = np.stack([joints['x'], joints['y'], joints['z']], axis=1).astype(np.float64)
    points[states == _LOST] = np.nan
    return JointCloud(points, states, joints['reprojection_error'].astype(np.float64),
                      joints['epipolar_residual'].astype(np.float64))


#: The person message's ``model``: the skeleton tracker's, the one owner of the skeleton.
PERSON_MODEL = 'skeleton'


def person_to_msg(person: PersonSkeleton) -> String:
    """The person's skeleton as a ``/skeleton/person`` message (JSON; module docstring)."""
    return String(data=json.dumps({
        'joint_names': list(JOINT_NAMES),
        'offsets': np.asarray(person.skeleton.offsets, dtype=float).tolist(),
        'pelvis_height': float(person.skeleton.pelvis_height),
        'version': int(person.version),
        'calibrated': bool(person.calibrated),
        'model': PERSON_MODEL,
        'stamp_ns': None if person.stamp_ns is None else int(person.stamp_ns),
    }))


def person_from_msg(msg: String) -> PersonSkeleton:
    """Read a ``/skeleton/person`` message.

    Raises:
        PersonConversionError: not JSON, a key missing or of the wrong type, other joint
            names, or offsets that do not make a ``Skeleton``.
    """
    try:
        data = json.loads(msg.data)
    except (TypeError, ValueError) as error:
        raise PersonConversionError(f'person message is not JSON: {error}') from None
    if not isinstance(data, dict):
        raise PersonConversionError(
            f'person message: expected a JSON object, got {type(data).__name__}')
    missing = [key for key in ('joint_names', 'offsets', 'pelvis_height', 'version',
                               'calibrated') if key not in data]
    if missing:
        raise PersonConversionError(f'person message: missing keys {missing}')
    if list(data['joint_names']) != list(JOINT_NAMES):
        raise PersonConversionError(
            f'person message: joint_names {data["joint_names"]} differ from JOINT_NAMES '
            f'{list(JOINT_NAMES)}')
    stamp = data.get('stamp_ns')
    if (not isinstance(data['version'], int) or not isinstance(data['calibrated'], bool)
            or not (stamp is None or isinstance(stamp, int))):
        raise PersonConversionError(
            'person message: version must be an integer, calibrated a boolean and stamp_ns '
            f'an integer or null, got {data["version"]!r}, {data["calibrated"]!r}, {stamp!r}')
    try:
        skeleton = Skeleton(offsets=np.asarray(data['offsets'], dtype=np.float64),
                            pelvis_height=float(data['pelvis_height']))
    except (TypeError, ValueError) as error:
        raise PersonConversionError(f'person message: {error}') from None
    return PersonSkeleton(skeleton, data['version'], data['calibrated'], stamp)


def _shaped(name: str, values, shape: tuple[int, ...]) -> np.ndarray:
    out = np.asarray(values)
    if out.shape != shape:
        raise CloudConversionError(f'{name}: expected shape {shape}, got {out.shape}')
    return out


def _pack_cloud(layout: CloudLayout, points: np.ndarray, stamp: Time | int,
                frame_id: str, out: PointCloud2 | None = None) -> PointCloud2:
    """A cloud of ``points`` ((N,) of ``layout.dtype()``), or ``out`` refilled with them.

    A publisher may pass the cloud it published last as ``out``: rclpy's ``publish``
    serialises synchronously, so the message is free again once published (provided nothing
    else kept it). Refilling skips building the message and its PointFields (~6 us) and,
    when the point count is the same, writes into the existing data buffer. ``out`` must
    come from the same function (its fields are taken as they are).
    """
    if out is None:
        msg = PointCloud2()
        msg.fields = layout.point_fields()
        msg.is_bigendian = False
        msg.point_step = layout.point_step
        msg.is_dense = False
    else:
        msg = out
    msg.header = make_header(stamp, frame_id)
    msg.height, msg.width = 1, points.shape[0]
    msg.row_step = layout.point_step * points.shape[0]
    if out is not None and len(out.data) == points.nbytes:
        np.frombuffer(out.data, dtype=np.uint8)[:] = points.view(np.uint8)
    else:
        msg.data = _bytes_array(points)
    return msg


def _unpack_cloud(layout: CloudLayout, msg: PointCloud2) -> np.ndarray:
    where = f'{layout.name} cloud'
    expected = {f.name: (f.offset, f.datatype, 1) for f in layout.fields}
    found = {f.name: (int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields}
    if found != expected:
        problems = [f'missing field {name!r}' for name in expected if name not in found]
        problems += [f'unexpected field {name!r}' for name in found if name not in expected]
        problems += [
            f'field {name!r}: expected offset {want[0]} {_DATATYPE_NAMES[want[1]]} count 1, '
            f'got offset {found[name][0]} '
            f'{_DATATYPE_NAMES.get(found[name][1], f"datatype {found[name][1]}")} '
            f'count {found[name][2]}'
            for name, want in expected.items() if name in found and found[name] != want]
        raise CloudConversionError(
            f'{where}: fields do not match the layout ({"; ".join(problems)}); expected '
            + ', '.join(f'{f.name}@{f.offset}:{_DATATYPE_NAMES[f.datatype]}'
                        for f in layout.fields))
    if msg.point_step != layout.point_step:
        raise CloudConversionError(
            f'{where}: point_step: expected {layout.point_step}, got {msg.point_step}')
    if msg.height != 1:
        raise CloudConversionError(
            f'{where}: height: expected 1 (an unordered cloud), got {msg.height}')
    if msg.row_step != layout.point_step * msg.width:
        raise CloudConversionError(
            f'{where}: row_step: expected point_step * width = {layout.point_step} * '
            f'{msg.width} = {layout.point_step * msg.width}, got {msg.row_step}')
    if len(msg.data) != msg.row_step:
        raise CloudConversionError(
            f'{where}: data: expected row_step * height = {msg.row_step} bytes for '
            f'{msg.width} points, got {len(msg.data)}')
    return np.frombuffer(msg.data, dtype=layout.dtype(bool(msg.is_bigendian)))


def _joint_rows(layout: CloudLayout, points: np.ndarray,
                allow_blobs: bool) -> tuple[np.ndarray, np.ndarray]:
    """Row of each joint (16,) in JOINT_NAMES order, and the rows of blob points."""
    joint = points['joint']
    if _in_published_order(joint, allow_blobs):
        return _JOINT_ORDER, np.arange(NUM_JOINTS, joint.size)
    is_blob = joint == BLOB_JOINT_INDEX
    blob_rows = np.flatnonzero(is_blob)
    if blob_rows.size and not allow_blobs:
        raise CloudConversionError(
            f'{layout.name} cloud: joint: {blob_rows.size} points with index '
            f'{BLOB_JOINT_INDEX} (blobs), expected only joint indices 0..{NUM_JOINTS - 1}')
    joint_rows = np.flatnonzero(~is_blob)
    ids = joint[joint_rows]
    bad = ids[ids >= NUM_JOINTS]
    if bad.size:
        raise CloudConversionError(
            f'{layout.name} cloud: joint: expected indices 0..{NUM_JOINTS - 1} (JOINT_NAMES)'
            f'{f" or {BLOB_JOINT_INDEX} (blob)" if allow_blobs else ""}, '
            f'got {sorted(set(bad.tolist()))}')
    counts = np.bincount(ids, minlength=NUM_JOINTS)
    if np.any(counts != 1):
        missing = [JOINT_NAMES[i] for i in np.flatnonzero(counts == 0)]
        repeated = [JOINT_NAMES[i] for i in np.flatnonzero(counts > 1)]
        raise CloudConversionError(
            f'{layout.name} cloud: joint: expected each of the {NUM_JOINTS} joints exactly '
            f'once, got {joint_rows.size} joint points (missing {missing}, repeated '
            f'{repeated})')
    order = np.empty(NUM_JOINTS, dtype=np.intp)
    order[ids] = joint_rows
    return order, blob_rows


_JOINT_ORDER = np.arange(NUM_JOINTS, dtype=np.intp)
_JOINT_ORDER.setflags(write=False)


def _in_published_order(joint: np.ndarray, allow_blobs: bool) -> bool:
    """Whether a cloud's ``joint`` column (N,) is 0..15 then only blobs, as published here.

    The clouds of this package always are, and checking that (~2 us) skips the general
    search for each joint's row (~7 us); any other order takes the general path.
    """
    if joint.size < NUM_JOINTS or (joint.size > NUM_JOINTS and not allow_blobs):
        return False
    return bool((joint[:NUM_JOINTS] == _JOINT_ORDER).all()
                and (joint[NUM_JOINTS:] == BLOB_JOINT_INDEX).all())


def _checked_states(layout: CloudLayout, states: np.ndarray) -> np.ndarray:
    """``states`` as uint8, checked to be ``TrackState`` values (any shape)."""
    if isinstance(states, np.ndarray) and states.dtype == np.uint8:
        if _IS_VALID_STATE[states].all():
            return states
    bad = ~np.isin(states, _VALID_STATES)
    if np.any(bad):
        rows = np.flatnonzero(bad)
        raise CloudConversionError(
            f'{layout.name} cloud: state: expected TrackState values '
            f'{[int(s) for s in _VALID_STATES]}, got '
            + ', '.join(f'{states[j]} for {JOINT_NAMES[j]}' for j in rows))
    return np.asarray(states, dtype=np.uint8)


# --------------------------------------------------------------------------------------------
# Skeleton outputs
# --------------------------------------------------------------------------------------------

JOINT_STATE_NAMES: tuple[str, ...] = DOF_NAMES
"""``JointState.name`` of /skeleton/joint_states: the 21 DOF, equal to the URDF's joints."""

_TRACKED_COLOUR = (0.1, 0.85, 0.2, 1.0)    # green
_PREDICTED_COLOUR = (1.0, 0.7, 0.0, 1.0)   # amber
_JOINTS_ID, _BONES_ID = 0, 1


def pose_to_joint_state(pose: SkeletonPose, stamp: Time | int, *,
                        out: JointState | None = None) -> JointState:
    """The /skeleton/joint_states message of one solved frame.

    Args:
        pose: the solver's output; ``dof_positions`` (21,) radians in ``DOF_NAMES`` order.
        stamp: capture stamp of the image pair.
        out: a message this function returned before, to refill and return (its names are
            kept: they never change); None for a new message. As for the clouds, a
            publisher may pass the message it published last (``publish`` serialises it at
            once).

    Returns:
        ``name`` = ``DOF_NAMES`` (always the same 21 names), ``position`` 1:1 with it,
        ``velocity`` and ``effort`` empty, no frame_id.

    Raises:
        StereoMocapError: ``dof_positions`` is not (21,) finite.
    """
    positions = np.asarray(pose.dof_positions, dtype=np.float64)
    if positions.shape != (len(JOINT_STATE_NAMES),) or not np.all(np.isfinite(positions)):
        raise StereoMocapError(
            f'dof_positions: expected ({len(JOINT_STATE_NAMES)},) finite radians, got '
            f'shape {positions.shape}')
    if out is None:
        msg = JointState()
        msg.name = list(JOINT_STATE_NAMES)
    else:
        msg = out
    msg.header = make_header(stamp, '')
    msg.position = array.array('d', positions.tobytes())
    return msg


def pose_to_root_pose(pose: SkeletonPose, stamp: Time | int, frame_id: str = 'world', *,
                      out: PoseStamped | None = None) -> PoseStamped:
    """The /skeleton/root_pose message: the pelvis frame in the world frame.

    Args:
        pose: ``root_position`` (3,) metres and ``root_orientation`` (4,) unit quaternion
            (x, y, z, w), both in the world frame (z up).
        stamp: capture stamp of the image pair.
        frame_id: the world frame's name.
        out: a message this function returned before, to refill and return (every field is
            written); None for a new message.

    Raises:
        StereoMocapError: the root position or orientation is not finite or mis-shaped.
    """
    position = np.asarray(pose.root_position, dtype=np.float64)
    quaternion = np.asarray(pose.root_orientation, dtype=np.float64)
    if (position.shape != (3,) or quaternion.shape != (4,)
            or not np.all(np.isfinite(position)) or not np.all(np.isfinite(quaternion))):
        raise StereoMocapError(
            f'root pose: expected a finite (3,) position and (4,) quaternion, got '
            f'{position.tolist()} and {quaternion.tolist()}')
    msg = PoseStamped() if out is None else out
    msg.header = make_header(stamp, frame_id)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, position)
    orientation = msg.pose.orientation
    orientation.x, orientation.y, orientation.z, orientation.w = map(float, quaternion)
    return msg


def skeleton_markers(points_world: np.ndarray, states: np.ndarray, stamp: Time | int,
                     frame_id: str = 'world', namespace: str = 'skeleton', *,
                     joint_diameter_m: float = 0.06, bone_width_m: float = 0.02,
                     lifetime_s: float = 0.25) -> MarkerArray:
    """RViz markers for the skeleton: joints as one SPHERE_LIST, bones as one LINE_LIST.

    Colours follow the state: TRACKED green, PREDICTED amber; LOST (or non-finite) joints and
    every bone touching one are left out, so no NaN is ever written. A bone is green only if
    both its ends are TRACKED. A list with nothing to show is sent as a DELETE of its id, so
    RViz drops it at once; otherwise the markers expire after ``lifetime_s``.

    Args:
        points_world: (16, 3) metres in ``frame_id``, ``JOINT_NAMES`` order.
        states: (16,) ``TrackState`` values.
        stamp: capture stamp of the image pair.
        frame_id: frame of the points.
        namespace: the markers' ``ns``; ids are 0 (joints) and 1 (bones).
        joint_diameter_m: sphere diameter, metres.
        bone_width_m: line width, metres.
        lifetime_s: how long RViz shows the markers without an update, seconds.

    Returns:
        Two markers: id 0 the joints, id 1 the bones (SEGMENTS).

    Raises:
        StereoMocapError: the arrays have the wrong shape.
    """
    points = np.asarray(points_world, dtype=np.float64)
    states = np.asarray(states)
    if points.shape != (NUM_JOINTS, 3) or states.shape != (NUM_JOINTS,):
        raise StereoMocapError(
            f'skeleton markers: expected ({NUM_JOINTS}, 3) points and ({NUM_JOINTS},) states, '
            f'got {points.shape} and {states.shape}')
    visible = (states != _LOST) & np.all(np.isfinite(points), axis=1)
    tracked = states == int(TrackState.TRACKED)
    colour = {True: _colour(_TRACKED_COLOUR), False: _colour(_PREDICTED_COLOUR)}
    header = make_header(stamp, frame_id)

    # One Point per visible joint, shared by the sphere list and the bones that end there (as
    # the colours are): building the ~45 Point messages was most of this function's cost.
    # Python floats from tolist() are the same values as float() of each numpy element.
    shown = {j: Point(x=x, y=y, z=z) for j, (x, y, z) in enumerate(points.tolist())
             if visible[j]}
    is_tracked = tracked.tolist()

    joints = _marker(header, namespace, _JOINTS_ID, Marker.SPHERE_LIST, joint_diameter_m,
                     lifetime_s)
    for j, point in shown.items():
        joints.points.append(point)
        joints.colors.append(colour[is_tracked[j]])
    bones = _marker(header, namespace, _BONES_ID, Marker.LINE_LIST, bone_width_m, lifetime_s)
    for parent, child in SEGMENTS:
        if parent in shown and child in shown:
            bone_colour = colour[is_tracked[parent] and is_tracked[child]]
            bones.points.extend((shown[parent], shown[child]))
            bones.colors.extend((bone_colour, bone_colour))
    out = MarkerArray()
    for marker in (joints, bones):
        if not marker.points:
            marker.action = Marker.DELETE
        out.markers.append(marker)
    return out


def _marker(header: Header, namespace: str, marker_id: int, marker_type: int, size_m: float,
            lifetime_s: float) -> Marker:
    marker = Marker()
    marker.header = Header(stamp=header.stamp, frame_id=header.frame_id)
    marker.ns, marker.id = namespace, marker_id
    marker.type, marker.action = marker_type, Marker.ADD
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = float(size_m)
    marker.color = _colour(_TRACKED_COLOUR)  # per-point colours override it
    marker.lifetime = _duration(lifetime_s)
    return marker


def _colour(rgba: tuple[float, float, float, float]) -> ColorRGBA:
    return ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
