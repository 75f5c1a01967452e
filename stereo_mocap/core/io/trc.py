"""Read a TRC marker file (OpenSim / Pose2Sim), and bring Pose2Sim's markers into our frame.

TRC is tab-separated text::

    PathFileType  4  (X/Y/Z)  <file name>
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  ...   <- header keys
    60        60          100        21          m      60            ...   <- their values
    Frame#  Time  RHip  <tab>  <tab>  RKnee ...                              <- marker names
            X1    Y1    Z1     X2 ...                                       <- axis labels
    1       0.0167  x  y  z  x  y  z ...                                     <- one row a frame

An empty field is a gap (the marker was not seen): it reads as NaN.

Pose2Sim's TRC files (``pose-3d/*.trc``) are in an OpenSim frame, Y up: TRC (X, Y, Z) =
calibration world (Y, Z, X), the world being Z up (``WORLD_FROM_POSE2SIM_TRC``). Their
``Frame#`` k is video frame k - 1 (the first row is frame 1, time 1/rate). Both were checked
on the Pose2Sim demo by reprojecting the markers onto the OpenPose keypoints of all four
cameras (``benchmarks/results/pose2sim.md``; shared/data/real/SOURCES.md, section 1b).
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo_mocap.core.errors import PoseDataError
from stereo_mocap.core.io.keypoints import gather_joints

_METRES_PER_UNIT = {'m': 1.0, 'cm': 0.01, 'mm': 0.001}
_REQUIRED_KEYS = ('DataRate', 'NumFrames', 'NumMarkers', 'Units')
# Rows of a TRC file before the frames: file type, header keys, header values, names, axes.
_HEADER_LINES = 5

# world = WORLD_FROM_POSE2SIM_TRC @ trc: world X = TRC Z, world Y = TRC X, world Z = TRC Y.
# A cyclic permutation of the axes, so a proper rotation (det +1), not a mirror.
WORLD_FROM_POSE2SIM_TRC = np.array([[0.0, 0.0, 1.0],
                                    [1.0, 0.0, 0.0],
                                    [0.0, 1.0, 0.0]])
WORLD_FROM_POSE2SIM_TRC.setflags(write=False)
# Pose2Sim TRC frame number minus the video frame it was triangulated from.
POSE2SIM_TRC_FRAME_OFFSET = 1


@dataclass(frozen=True)
class TrcData:
    """The markers of one TRC file.

    Attributes:
        positions: (F, M, 3) float64 metres in the file's own axes; NaN for a gap.
        marker_names: the M marker names, in column order.
        frame_rate_hz: the header's ``DataRate``, frames per second.
        frame_numbers: (F,) int64, the ``Frame#`` column.
        times_s: (F,) float64, the ``Time`` column, seconds.
    """

    positions: np.ndarray
    marker_names: tuple[str, ...]
    frame_rate_hz: float
    frame_numbers: np.ndarray
    times_s: np.ndarray


def _fields(line: str) -> list[str]:
    return [field.strip() for field in line.rstrip('\r\n').split('\t')]


def _header(path: Path, lines: list[str]) -> dict[str, str]:
    if len(lines) < _HEADER_LINES or not lines[0].startswith('PathFileType'):
        raise PoseDataError(f'{path}: not a TRC file (expected a "PathFileType" first line '
                            f'and {_HEADER_LINES} header lines)')
    keys, values = _fields(lines[1]), _fields(lines[2])
    header = dict(zip(keys, values, strict=False))
    for key in _REQUIRED_KEYS:
        if not header.get(key):
            raise PoseDataError(f'{path}: header line 2/3: {key} missing')
    return header


def _header_number(path: Path, header: dict[str, str], key: str, kind: type):
    try:
        value = kind(float(header[key])) if kind is int else float(header[key])
    except ValueError:
        raise PoseDataError(f'{path}: header {key} = {header[key]!r} is not a number') from None
    if not value > 0:
        raise PoseDataError(f'{path}: header {key} = {header[key]!r} must be positive')
    return value


def _marker_names(path: Path, line: str, count: int) -> tuple[str, ...]:
    fields = _fields(line)
    if fields[:2] != ['Frame#', 'Time']:
        raise PoseDataError(f'{path}: line 4 must start with "Frame#" and "Time", got '
                            f'{fields[:2]}')
    names = tuple(name for name in fields[2:] if name)
    if len(names) != count:
        raise PoseDataError(f'{path}: header NumMarkers = {count} but line 4 names '
                            f'{len(names)} markers')
    return names


def read_trc(path: str | Path) -> TrcData:
    """Read a TRC file.

    Args:
        path: the ``.trc`` file.

    Returns:
        The markers in metres (the header's ``Units`` applied), their names and the frames.

    Raises:
        PoseDataError: unreadable file, a missing header key, unknown units, a marker count
            that does not match the names, a non-numeric field, or a frame count that does not
            match ``NumFrames``; the message names the file and the line.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise PoseDataError(f'{path}: cannot read the TRC file: {err}') from None
    header = _header(path, lines)
    units = header['Units']
    if units not in _METRES_PER_UNIT:
        raise PoseDataError(f'{path}: header Units = {units!r}; expected one of '
                            f'{sorted(_METRES_PER_UNIT)}')
    frame_rate = _header_number(path, header, 'DataRate', float)
    num_frames = _header_number(path, header, 'NumFrames', int)
    num_markers = _header_number(path, header, 'NumMarkers', int)
    names = _marker_names(path, lines[3], num_markers)
    width = 2 + 3 * num_markers
    rows = []
    for number, line in enumerate(lines[_HEADER_LINES:], start=_HEADER_LINES + 1):
        if not line.strip():
            continue        # some writers leave a blank line after the axis labels
        fields = _fields(line)
        if len(fields) > width and any(fields[width:]):
            raise PoseDataError(f'{path}: line {number} has {len(fields)} fields, more than '
                                f'the {width} of Frame#, Time and {num_markers} markers')
        # Trailing gaps may be written as nothing at all: pad them.
        fields = fields[:width] + [''] * (width - len(fields))
        try:
            rows.append([float(f) if f else np.nan for f in fields])
        except ValueError:
            raise PoseDataError(f'{path}: line {number}: a field is not a number') from None
    if len(rows) != num_frames:
        raise PoseDataError(f'{path}: header NumFrames = {num_frames} but the file has '
                            f'{len(rows)} frames')
    table = np.array(rows, dtype=np.float64).reshape(num_frames, width)
    if not np.all(np.isfinite(table[:, :2])):
        raise PoseDataError(f'{path}: every frame needs its Frame# and Time')
    positions = table[:, 2:].reshape(num_frames, num_markers, 3) * _METRES_PER_UNIT[units]
    frame_numbers = table[:, 0].astype(np.int64)
    times = table[:, 1].copy()
    for array in (positions, frame_numbers, times):
        array.setflags(write=False)
    return TrcData(positions, names, frame_rate, frame_numbers, times)


def pose2sim_trc_to_world(positions: np.ndarray) -> np.ndarray:
    """Pose2Sim TRC axes (Y up) -> the calibration's world frame (Z up).

    Args:
        positions: (..., 3) metres in the TRC axes.

    Returns:
        (..., 3) metres in the world frame of the calibration the TRC was made with.
    """
    return np.asarray(positions, dtype=np.float64) @ WORLD_FROM_POSE2SIM_TRC.T


def pose2sim_trc_joints(trc: TrcData) -> np.ndarray:
    """A Pose2Sim TRC's markers as our 16 joints, in the world frame.

    Args:
        trc: a Pose2Sim TRC (marker names as in ``keypoints.KEYPOINT_OF_JOINT``).

    Returns:
        (F, 16, 3) metres, world frame, ``JOINT_NAMES`` order; NaN for pelvis and chest (no
        marker) and for gaps. Row i is TRC frame ``trc.frame_numbers[i]``, i.e. video frame
        ``trc.frame_numbers[i] - POSE2SIM_TRC_FRAME_OFFSET``.
    """
    return gather_joints(pose2sim_trc_to_world(trc.positions), trc.marker_names, fill=np.nan)
