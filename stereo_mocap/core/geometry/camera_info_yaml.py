"""Read and write ROS camera_info YAML files (the camera_calibration format).

This is the layout that ``camera_calibration_parsers`` reads and writes and that the ROS
``camera_calibration`` tool saves::

    image_width: 640
    image_height: 480
    camera_name: left
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    rectification_matrix: {rows: 3, cols: 3, data: [...]}
    projection_matrix: {rows: 3, cols: 4, data: [fx', 0, cx', Tx, 0, fy', cy', Ty, 0, 0, 1, 0]}

``distortion_model: rational_polynomial`` carries 8 coefficients instead
(``{rows: 1, cols: 8, data: [k1, k2, p1, p2, k3, k4, k5, k6]}``), as camera_calibration_parsers
writes it.

Frames and units follow sensor_msgs/CameraInfo: K maps the camera's optical frame to its
(distorted) pixels; the rectification matrix R rotates the optical frame into the rectified
frame; P projects the rectified frame to rectified pixels. For the right camera of a
horizontal stereo pair ``Tx = -fx' * B`` with the baseline ``B`` in metres; the left camera
has ``Tx = Ty = 0``.

Every configuration mistake raises :class:`CalibrationError` with a message naming the file,
the key, what was found and what was expected.
"""

import dataclasses
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import DISTORTION_MODELS, PinholeCamera
from stereo_mocap.core.geometry.stereo import StereoRig

SYNTHETIC_LEFT_NAME = 'synthetic_left'
SYNTHETIC_RIGHT_NAME = 'synthetic_right'
SYNTHETIC_LEFT_FILE = 'synthetic_left.yaml'
SYNTHETIC_RIGHT_FILE = 'synthetic_right.yaml'

# Structural entries of K and P (zeros and the homogeneous 1) are compared with this absolute
# tolerance: calibration tools print them rounded, but never as anything other than 0 or 1.
_STRUCTURE_ATOL = 1e-6
# Rectification rotations are checked with this tolerance on R R^T - I, loose enough for
# matrices printed with 6 decimals; they are then re-orthonormalised (see _nearest_rotation).
_ROTATION_ATOL = 1e-5
# Below this recovered baseline (metres) the right camera's P carries no usable translation.
_MIN_BASELINE_M = 1e-6

# PyYAML implements YAML 1.1, whose floats need a dot and a signed exponent: '1e-05', which
# yaml-cpp and YAML 1.2 writers emit, loads as a string. Accept such strings when they are a
# plain decimal number (no 'nan'/'inf' words, no underscores).
_NUMBER_RE = re.compile(r'[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?')


@dataclass(frozen=True)
class CameraInfo:
    """One camera_info file: intrinsics plus the rectification data.

    Attributes:
        camera: intrinsics, size and name of the camera (K, D of 5 or 8, pixels).
        rectification: (3, 3) R, rotation from the camera's optical frame to its rectified
            frame (identity for a monocular camera).
        projection: (3, 4) P, rectified frame (metres) to rectified pixels; for the right
            camera of a stereo pair ``P[0, 3] = -fx' * B``.
    """

    camera: PinholeCamera
    rectification: np.ndarray
    projection: np.ndarray

    def __post_init__(self):
        r = np.array(self.rectification, dtype=np.float64)
        p = np.array(self.projection, dtype=np.float64)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise CalibrationError(
                f'camera {self.camera.name!r}: rectification must be a finite 3x3 matrix, '
                f'got shape {r.shape}')
        if p.shape != (3, 4) or not np.all(np.isfinite(p)):
            raise CalibrationError(
                f'camera {self.camera.name!r}: projection must be a finite 3x4 matrix, '
                f'got shape {p.shape}')
        r.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, 'rectification', r)
        object.__setattr__(self, 'projection', p)

    @classmethod
    def monocular(cls, camera: PinholeCamera) -> 'CameraInfo':
        """camera_info for an unrectified single camera: ``R = I`` and ``P = [K | 0]``."""
        return cls(camera, np.eye(3), np.hstack([camera.camera_matrix, np.zeros((3, 1))]))


def stereo_camera_infos(rig: StereoRig) -> tuple[CameraInfo, CameraInfo]:
    """The two camera_info records of a stereo rig, rectified with ``rig.rectification()``.

    Args:
        rig: the stereo pair; its cameras' names become the ``camera_name`` entries.

    Returns:
        (left, right) camera_info records; the right projection carries ``-fx' * B`` in
        ``P[0, 3]`` (pixels times metres).
    """
    r1, r2, p1, p2 = rig.rectification()
    return CameraInfo(rig.left, r1, p1), CameraInfo(rig.right, r2, p2)


def read_camera_info(path) -> CameraInfo:
    """Read one camera_info YAML file (plumb_bob or rational_polynomial distortion).

    ``camera_name`` may be absent, as ``camera_calibration_parsers`` allows; the file's stem
    is used instead. Every other key is required.

    Args:
        path: the YAML file (str or path-like).

    Returns:
        The camera, with its rectification R (3, 3), re-orthonormalised, and projection
        P (3, 4).

    Raises:
        CalibrationError: the file is missing or unreadable, is not valid YAML, or a key is
            missing or malformed. The message names the file and the key.
    """
    source = str(path)
    doc = _load_yaml(source)
    width = _read_image_size(doc, 'image_width', source)
    height = _read_image_size(doc, 'image_height', source)
    name = doc.get('camera_name', Path(source).stem)
    if name is None or isinstance(name, (dict, list)):
        raise CalibrationError(f'{source}: camera_name: expected a string, got {name!r}')
    models = ' or '.join(map(repr, DISTORTION_MODELS))
    model = _require(doc, 'distortion_model', source, models)
    if model not in DISTORTION_MODELS:
        raise CalibrationError(
            f'{source}: distortion_model: expected {models}, got {model!r} '
            f'(fisheye / equidistant lenses are not supported)')
    k = _read_matrix(doc, 'camera_matrix', 3, 3, source)
    count = DISTORTION_MODELS[model]
    d = _read_matrix(doc, 'distortion_coefficients', 1, count, source,
                     f'distortion_model {model} has {count}').reshape(count)
    r = _read_matrix(doc, 'rectification_matrix', 3, 3, source)
    p = _read_matrix(doc, 'projection_matrix', 3, 4, source)
    _check_intrinsics(k, k, 'camera_matrix', "[fx, s, cx, 0, fy, cy, 0, 0, 1]", source)
    _check_intrinsics(p[:, :3], p, 'projection_matrix',
                      "[fx', 0, cx', Tx, 0, fy', cy', Ty, 0, 0, 1, 0]", source)
    if abs(p[2, 3]) > _STRUCTURE_ATOL:
        raise CalibrationError(
            f'{source}: projection_matrix: expected P[2, 3] = 0 (last row [0, 0, 1, 0]), '
            f'got {p[2, 3]:g}')
    r = _check_rotation(r, 'rectification_matrix', source)
    try:
        camera = PinholeCamera(width, height, k, d, name=str(name))
        return CameraInfo(camera, r, p)
    except CalibrationError as error:
        raise CalibrationError(f'{source}: {error}') from None


def write_camera_info(path, info: CameraInfo) -> None:
    """Write one camera_info YAML file in the camera_calibration layout.

    Numbers are written with Python's shortest exact float repr, so reading the file back
    reproduces K, D, R and P bit for bit (R up to re-orthonormalisation, ~1e-16).

    Args:
        path: the YAML file to create or overwrite (str or path-like).
        info: the camera and its rectification data.

    Raises:
        CalibrationError: the file cannot be written.
    """
    camera = info.camera
    doc = {
        'image_width': camera.width,
        'image_height': camera.height,
        'camera_name': camera.name,
        'camera_matrix': _matrix_entry(camera.camera_matrix, 3, 3),
        'distortion_model': camera.distortion_model,
        'distortion_coefficients': _matrix_entry(camera.distortion, 1, camera.distortion.size),
        'rectification_matrix': _matrix_entry(info.rectification, 3, 3),
        'projection_matrix': _matrix_entry(info.projection, 3, 4),
    }
    # default_flow_style=None puts only the all-scalar data lists in flow style, which is the
    # conventional layout; the wide line width keeps each list on one line.
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=4096)
    try:
        Path(path).write_text(text, encoding='utf-8')
    except OSError as error:
        raise CalibrationError(f'{path}: cannot write camera_info: {error}') from None


def read_stereo_calibration(left_path, right_path) -> StereoRig:
    """Read a stereo pair's two camera_info files and recover the rig's R and T.

    R and T come from the rectification matrices and the right projection P2 (see
    ``StereoRig.from_rectification``); the left P must have ``Tx = Ty = 0``.

    Args:
        left_path: the left camera's YAML file.
        right_path: the right camera's YAML file.

    Returns:
        The rig, ``x_r = R @ x_l + T`` with T in metres.

    Raises:
        CalibrationError: either file is invalid, the image sizes differ, the left P carries
            a translation, or the right P carries no baseline.
    """
    return stereo_rig_from_infos(read_camera_info(left_path), read_camera_info(right_path),
                                 str(left_path), str(right_path))


def stereo_rig_from_infos(left: CameraInfo, right: CameraInfo, left_source: str = 'left',
                          right_source: str = 'right',
                          size_key: str = 'image_width, image_height',
                          projection_key: str = 'projection_matrix') -> StereoRig:
    """Check that two cameras' calibrations make a stereo pair, and build the rig.

    Shared by the YAML files and the camera_info messages; the sources and key names only
    word the errors.

    Args:
        left: the left camera's calibration.
        right: the right camera's calibration.
        left_source: where the left one came from (a file name, a topic).
        right_source: where the right one came from.
        size_key: the name of the image size fields in that source.
        projection_key: the name of the projection matrix field in that source.

    Raises:
        CalibrationError: the image sizes differ, the left P carries a translation, or the
            right P carries no baseline.
    """
    if left.camera.size != right.camera.size:
        raise CalibrationError(
            f'{right_source}: {size_key}: expected '
            f'{left.camera.width}x{left.camera.height} as in {left_source}, '
            f'got {right.camera.width}x{right.camera.height}')
    left_offset = left.projection[:2, 3]
    if np.any(np.abs(left_offset) > _STRUCTURE_ATOL):
        raise CalibrationError(
            f'{left_source}: {projection_key}: expected Tx = Ty = 0 for the left camera of '
            f'a stereo pair, got Tx = {left_offset[0]:g}, Ty = {left_offset[1]:g} '
            f'(are the left and right swapped?)')
    p2 = right.projection
    baseline_rect = np.linalg.solve(p2[:, :3], p2[:, 3])
    if np.linalg.norm(baseline_rect) < _MIN_BASELINE_M:
        raise CalibrationError(
            f"{right_source}: {projection_key}: expected the right camera's Tx = -fx' * B "
            f'for a non-zero baseline (a baseline B > 0), got Tx = {p2[0, 3]:g}, '
            f'Ty = {p2[1, 3]:g} '
            f'(baseline {np.linalg.norm(baseline_rect):g} m)')
    try:
        return StereoRig.from_rectification(
            left.camera, right.camera, left.rectification, right.rectification, p2)
    except CalibrationError as error:
        raise CalibrationError(f'{left_source}, {right_source}: {error}') from None


def write_stereo_calibration(rig: StereoRig, left_path, right_path) -> None:
    """Write a stereo rig as two camera_info files, rectified with ``rig.rectification()``.

    Args:
        rig: the stereo pair; its cameras' names become the ``camera_name`` entries.
        left_path: the left camera's YAML file to create or overwrite.
        right_path: the right camera's YAML file; its P carries ``-fx' * B`` in ``P[0, 3]``.

    Raises:
        CalibrationError: a file cannot be written.
    """
    left, right = stereo_camera_infos(rig)
    write_camera_info(left_path, left)
    write_camera_info(right_path, right)


def synthetic_rig() -> StereoRig:
    """The synthetic scene's rig: ``StereoRig.parallel(640, 480, 500.0, 0.3)``, named cameras.

    Returns:
        Ideal 640x480 cameras with a 500 px focal length and a 0.3 m horizontal baseline,
        named ``synthetic_left`` and ``synthetic_right``.
    """
    rig = StereoRig.parallel(640, 480, 500.0, 0.3)
    return dataclasses.replace(
        rig,
        left=dataclasses.replace(rig.left, name=SYNTHETIC_LEFT_NAME),
        right=dataclasses.replace(rig.right, name=SYNTHETIC_RIGHT_NAME))


def write_synthetic_calibration(directory) -> tuple[Path, Path]:
    """Write ``synthetic_left.yaml`` and ``synthetic_right.yaml`` for :func:`synthetic_rig`.

    Regenerate the committed files with
    ``python -m stereo_mocap.core.geometry.camera_info_yaml config/calibration``.

    Args:
        directory: an existing directory (str or path-like).

    Returns:
        The left and right file paths.
    """
    left_path = Path(directory) / SYNTHETIC_LEFT_FILE
    right_path = Path(directory) / SYNTHETIC_RIGHT_FILE
    write_stereo_calibration(synthetic_rig(), left_path, right_path)
    return left_path, right_path


def _load_yaml(source: str) -> dict:
    try:
        with open(source, encoding='utf-8') as stream:
            doc = yaml.safe_load(stream)
    except FileNotFoundError:
        raise CalibrationError(f'{source}: camera_info file not found') from None
    except (OSError, UnicodeDecodeError) as error:
        raise CalibrationError(f'{source}: cannot read camera_info file: {error}') from None
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(error, 'problem', None) or str(error)
        raise CalibrationError(f'{source}: not valid YAML{where}: {problem}') from None
    if not isinstance(doc, dict):
        found = 'an empty file' if doc is None else f'a {type(doc).__name__}'
        raise CalibrationError(
            f'{source}: expected a camera_info mapping (image_width, image_height, '
            f'camera_matrix, ...), got {found}')
    return doc


def _require(doc: dict, key: str, source: str, expected: str):
    if key not in doc:
        raise CalibrationError(f'{source}: {key}: missing, expected {expected}')
    return doc[key]


def _read_image_size(doc: dict, key: str, source: str) -> int:
    value = _require(doc, key, source, 'a positive integer (pixels)')
    # bool is an int subclass; 'true' is never a size.
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise CalibrationError(
            f'{source}: {key}: expected a positive integer (pixels), got {value!r}')
    return value


def _read_number(value, key: str, index: int, source: str) -> float:
    number = None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        number = float(value)
    elif isinstance(value, str) and _NUMBER_RE.fullmatch(value.strip()):
        number = float(value)
    if number is None or not math.isfinite(number):
        raise CalibrationError(
            f'{source}: {key}: data[{index}]: expected a finite number, got {value!r}')
    return number


def _read_matrix(doc: dict, key: str, rows: int, cols: int, source: str,
                 why: str = '') -> np.ndarray:
    expected = f'rows: {rows}, cols: {cols} with {rows * cols} numbers'
    if why:
        expected += f' ({why})'
    entry = _require(doc, key, source, f'a mapping with {expected}')
    if not isinstance(entry, dict):
        raise CalibrationError(
            f'{source}: {key}: expected a mapping with {expected}, got {entry!r}')
    data = entry.get('data')
    found_rows, found_cols = entry.get('rows'), entry.get('cols')
    if (not isinstance(data, list) or found_rows != rows or found_cols != cols
            or isinstance(found_rows, bool) or isinstance(found_cols, bool)
            or len(data) != rows * cols):
        found_data = f'{len(data)} numbers' if isinstance(data, list) else f'data: {data!r}'
        raise CalibrationError(
            f'{source}: {key}: expected {expected}, '
            f'got rows: {found_rows!r}, cols: {found_cols!r} with {found_data}')
    values = [_read_number(value, key, index, source) for index, value in enumerate(data)]
    return np.array(values, dtype=np.float64).reshape(rows, cols)


def _check_intrinsics(k: np.ndarray, shown: np.ndarray, key: str, layout: str,
                      source: str) -> None:
    """Check that (3, 3) ``k`` is upper triangular, focal lengths > 0, k22 = 1; show ``shown``."""
    structure = np.array([k[1, 0], k[2, 0], k[2, 1], k[2, 2] - 1.0])
    if np.any(np.abs(structure) > _STRUCTURE_ATOL) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise CalibrationError(
            f'{source}: {key}: expected {layout} with focal lengths > 0, '
            f'got {_format_numbers(shown)}')


def _check_rotation(r: np.ndarray, key: str, source: str) -> np.ndarray:
    error = np.abs(r @ r.T - np.eye(3)).max()
    if error > _ROTATION_ATOL or np.linalg.det(r) <= 0:
        raise CalibrationError(
            f'{source}: {key}: expected a rotation (R R^T = I within {_ROTATION_ATOL:g}, '
            f'det +1), got {_format_numbers(r)} (|R R^T - I| = {error:.3g}, '
            f'det {np.linalg.det(r):.6g})')
    return _nearest_rotation(r)


def _nearest_rotation(r: np.ndarray) -> np.ndarray:
    # Files print R rounded; composing two rounded rotations (R2^T R1) would fail StereoRig's
    # strict orthonormality check, so snap to the nearest rotation (orthogonal Procrustes).
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def _matrix_entry(matrix: np.ndarray, rows: int, cols: int) -> dict:
    data = [float(value) for value in np.asarray(matrix, dtype=np.float64).reshape(-1)]
    return {'rows': rows, 'cols': cols, 'data': data}


def _format_numbers(matrix: np.ndarray) -> str:
    return '[' + ', '.join(f'{value:.6g}' for value in matrix.reshape(-1)) + ']'


if __name__ == '__main__':
    for written in write_synthetic_calibration(sys.argv[1] if len(sys.argv) > 1 else '.'):
        print(written)
