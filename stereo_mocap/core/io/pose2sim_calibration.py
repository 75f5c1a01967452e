"""Read a Pose2Sim / anipose TOML calibration into calibrated views.

The format (Pose2Sim ``Calib_*.toml``, anipose ``calibration.toml``): one table per camera,
plus an optional ``[metadata]`` table that is not a camera::

    [cam_01]
    name = "cam_01"
    size = [ 1088.0, 1920.0]                # image width, height, pixels
    matrix = [ [fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    distortions = [ k1, k2, p1, p2]         # OpenCV order; a fifth value is k3
    rotation = [ rx, ry, rz]                # Rodrigues vector, world -> camera
    translation = [ tx, ty, tz]             # metres, x_cam = R x_world + t
    fisheye = false

The world frame is whatever the calibration was made in: for the Pose2Sim demo it is the
Qualisys lab frame, Z up, metres (shared/data/real/SOURCES.md, section 1). Only the pinhole +
plumb_bob model is supported: ``fisheye = true`` is rejected rather than read wrongly.
"""

import tomllib
from pathlib import Path

import cv2
import numpy as np

from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.views import CalibratedView

# Top-level tables that describe the calibration, not a camera.
_NOT_CAMERAS = frozenset({'metadata'})


class _Section:
    """One camera table, with errors that name the file, the section and the key."""

    def __init__(self, path: Path, name: str, table: dict):
        self.path, self.name, self.table = path, name, table

    def error(self, key: str, problem: str) -> CalibrationError:
        return CalibrationError(f'{self.path}: [{self.name}] {key}: {problem}')

    def array(self, key: str, shapes: tuple[tuple[int, ...], ...], what: str) -> np.ndarray:
        if key not in self.table:
            raise self.error(key, f'missing (expected {what})')
        try:
            value = np.array(self.table[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise self.error(key, f'must be {what}, got {self.table[key]!r}') from None
        if value.shape not in shapes:
            raise self.error(key, f'must be {what}, got shape {value.shape}')
        if not np.all(np.isfinite(value)):
            raise self.error(key, f'must be finite, got {self.table[key]!r}')
        return value


def _view(path: Path, section: str, table: dict) -> CalibratedView:
    s = _Section(path, section, table)
    name = table.get('name', section)
    if not isinstance(name, str) or not name:
        raise s.error('name', f'must be a non-empty string, got {name!r}')
    fisheye = table.get('fisheye', False)
    if not isinstance(fisheye, bool):
        raise s.error('fisheye', f'must be true or false, got {fisheye!r}')
    if fisheye:
        raise s.error('fisheye', 'fisheye cameras are not supported (pinhole + plumb_bob only)')
    size = s.array('size', ((2,),), '[width, height] in pixels')
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise s.error('size', f'must be two positive whole numbers, got {size.tolist()}')
    matrix = s.array('matrix', ((3, 3),), 'a 3x3 camera matrix K (pixels)')
    distortion = s.array('distortions', ((4,), (5,)), '[k1, k2, p1, p2] or [k1, k2, p1, p2, k3]')
    rvec = s.array('rotation', ((3,),), 'a Rodrigues vector [rx, ry, rz] (radians)')
    translation = s.array('translation', ((3,),), '[tx, ty, tz] in metres')
    # plumb_bob has five coefficients; a 4-term calibration has no k3 term, i.e. k3 = 0.
    distortion = np.concatenate([distortion, np.zeros(5 - distortion.size)])
    try:
        camera = PinholeCamera(int(size[0]), int(size[1]), matrix, distortion, name=name)
        return CalibratedView(name, camera, cv2.Rodrigues(rvec)[0], translation)
    except CalibrationError as err:
        raise CalibrationError(f'{path}: [{section}]: {err}') from None


def read_pose2sim_calibration(path: str | Path) -> list[CalibratedView]:
    """Read every camera of a Pose2Sim/anipose TOML calibration.

    Args:
        path: the ``.toml`` file.

    Returns:
        One view per camera table, in file order (``[metadata]`` skipped); each view's name is
        the table's ``name`` key, or the table name when there is none.

    Raises:
        CalibrationError: unreadable file, invalid TOML, no camera table, or a missing or
            malformed key; the message names the file, the ``[section]`` and the key.
    """
    path = Path(path)
    try:
        with path.open('rb') as stream:
            document = tomllib.load(stream)
    except OSError as err:
        raise CalibrationError(f'{path}: cannot read the calibration: {err}') from None
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f'{path}: not valid TOML: {err}') from None
    views = [_view(path, section, table) for section, table in document.items()
             if isinstance(table, dict) and section not in _NOT_CAMERAS]
    if not views:
        raise CalibrationError(f'{path}: no camera table (expected [cam_01] ... sections with '
                               f'matrix, distortions, rotation, translation, size)')
    names = [view.name for view in views]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise CalibrationError(f'{path}: camera name(s) {duplicates} used by several sections')
    return views
