"""The rig's pose in the world as a ROS params file for the triangulator.

``calibrate --world`` writes it and the nodes load it (``--params-file world.yaml``)::

    /**/triangulator:
      ros__parameters:
        world_from_left_rotation: [r00, r01, r02, r10, r11, r12, r20, r21, r22]
        world_from_left_translation: [x, y, z]

The rotation is row-major and maps the left optical frame into the world frame (z up); the
translation is the left optical centre in the world, metres: ``x_world = R x_left + t``.
"""

from pathlib import Path

import numpy as np
import yaml

from stereo_mocap.core.errors import CalibrationError

_NODE = '/**/triangulator'
ROTATION_KEY = 'world_from_left_rotation'
TRANSLATION_KEY = 'world_from_left_translation'


def write_world_pose(path, world_from_left: tuple[np.ndarray, np.ndarray],
                     comment: str = '') -> Path:
    """Write ``world_from_left`` as a triangulator params file; ``comment`` heads it."""
    rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
    path = Path(path)
    header = ''.join(f'# {line}\n' for line in comment.splitlines())
    path.write_text(
        f'{header}{_NODE}:\n  ros__parameters:\n'
        f'    {ROTATION_KEY}: {_numbers(rotation.reshape(-1))}\n'
        f'    {TRANSLATION_KEY}: {_numbers(position)}\n')
    return path


def _numbers(values) -> str:
    """A YAML flow list of floats in Python's round-trip repr (read back exactly)."""
    return '[' + ', '.join(repr(float(v)) for v in values) + ']'


def read_world_pose(path) -> tuple[np.ndarray, np.ndarray]:
    """``world_from_left`` ((3, 3) rotation, (3,) position in metres) from a params file.

    Raises:
        CalibrationError: a missing or malformed file, or a rotation that is not one.
    """
    try:
        doc = yaml.safe_load(Path(path).read_text())
        values = doc[_NODE]['ros__parameters']
        rotation = np.array(values[ROTATION_KEY], dtype=np.float64).reshape(3, 3)
        position = np.array(values[TRANSLATION_KEY], dtype=np.float64).reshape(3)
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        raise CalibrationError(
            f'{path}: not a world pose params file ({type(error).__name__}: {error}); '
            f'calibrate --world writes one') from error
    if (not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
            or np.linalg.det(rotation) <= 0):
        raise CalibrationError(f'{path}: {ROTATION_KEY} is not a rotation (R R^T = I, det +1)')
    return rotation, position
