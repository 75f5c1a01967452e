"""Read OpenPose JSON keypoints (one file per frame) into arrays, and map them to our joints.

An OpenPose JSON file (format version 1.3) holds ``{"people": [{"pose_keypoints_2d": [u0,
v0, c0, u1, v1, c1, ...]}, ...]}``: per person, K keypoints as (u, v) raw image pixels
((0, 0) the centre of the top-left pixel) and a confidence in [0, 1]; a keypoint it did not
find is written as (0, 0, 0). The keypoint order here is BODY_25B (OpenPose's experimental
model, used by the Pose2Sim demo; OpenPose's own names for 17 and 18 are ``UpperNeck`` and
``HeadTop``, Pose2Sim's are ``Neck`` and ``Head``, used here).

A folder holds one file per frame; the frame number is the last run of digits in the file
name (``cam01.0042.json`` and OpenPose's ``<video>_000000000042_keypoints.json`` are both
frame 42), and files are ordered by it.
"""

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo_mocap.core.errors import PoseDataError
from stereo_mocap.core.io.keypoints import gather_joints

BODY_25B_NAMES: tuple[str, ...] = (
    'Nose', 'LEye', 'REye', 'LEar', 'REar',
    'LShoulder', 'RShoulder', 'LElbow', 'RElbow', 'LWrist', 'RWrist',
    'LHip', 'RHip', 'LKnee', 'RKnee', 'LAnkle', 'RAnkle',
    'Neck', 'Head',
    'LBigToe', 'LSmallToe', 'LHeel', 'RBigToe', 'RSmallToe', 'RHeel',
)
_LAST_NUMBER = re.compile(r'(\d+)(?!.*\d)')


@dataclass(frozen=True)
class OpenPoseSequence:
    """One camera's keypoints over a sequence of frames (one person per frame).

    Attributes:
        pixels: (F, K, 2) float64 raw image pixels (u, v); NaN where the confidence is 0.
        confidences: (F, K) float64 in [0, 1]; 0 for a keypoint not found and for every
            keypoint of a frame without a person.
        frame_numbers: (F,) int64, each row's frame number (from its file name), increasing.
        keypoint_names: the K keypoint names, in column order.
    """

    pixels: np.ndarray
    confidences: np.ndarray
    frame_numbers: np.ndarray
    keypoint_names: tuple[str, ...]

    @property
    def num_frames(self) -> int:
        """Number of frames (files) read."""
        return int(self.frame_numbers.shape[0])

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        """This sequence in our joint order: see ``to_joints``."""
        return to_joints(self.pixels, self.confidences, self.keypoint_names)


def to_joints(pixels: np.ndarray, confidences: np.ndarray,
              keypoint_names: Sequence[str] = BODY_25B_NAMES) -> tuple[np.ndarray, np.ndarray]:
    """Map detector keypoints onto our 16 joints (``keypoints.KEYPOINT_OF_JOINT``).

    Args:
        pixels: (F, K, 2) raw pixels.
        confidences: (F, K) in [0, 1].
        keypoint_names: the K names (default BODY_25B).

    Returns:
        (F, 16, 2) pixels and (F, 16) confidences in ``JOINT_NAMES`` order; pelvis and chest
        (no keypoint) are NaN with confidence 0, as is any joint whose confidence is 0.
    """
    joint_pixels = gather_joints(pixels, keypoint_names, fill=np.nan)
    joint_confidences = gather_joints(confidences, keypoint_names, fill=0.0)
    joint_pixels[joint_confidences <= 0.0] = np.nan
    return joint_pixels, joint_confidences


def _person_keypoints(path: Path, person, index: int, count: int) -> np.ndarray | None:
    """(K, 3) one person's (u, v, confidence), or None for an empty person entry."""
    if not isinstance(person, dict):
        raise PoseDataError(f'{path}: people[{index}] must be an object, got '
                            f'{type(person).__name__}')
    values = person.get('pose_keypoints_2d')
    # Pose2Sim's person association writes {} for a camera where it kept nobody.
    if values is None or (isinstance(values, list) and not values):
        return None
    if not isinstance(values, list) or len(values) != 3 * count:
        size = len(values) if isinstance(values, list) else type(values).__name__
        raise PoseDataError(f'{path}: people[{index}].pose_keypoints_2d must hold {3 * count} '
                            f'numbers ({count} keypoints x (u, v, confidence)), got {size}')
    try:
        keypoints = np.array(values, dtype=np.float64).reshape(count, 3)
    except (TypeError, ValueError):
        raise PoseDataError(f'{path}: people[{index}].pose_keypoints_2d must hold numbers'
                            ) from None
    return keypoints


def read_openpose_frame(path: str | Path, num_keypoints: int = len(BODY_25B_NAMES)
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Read one OpenPose JSON file: the keypoints of its most confident person.

    With several people, the one with the largest sum of confidences is kept (a partly
    seen bystander scores lower than the full body); with one, that one (``people[0]``).

    Args:
        path: the JSON file.
        num_keypoints: K, keypoints per person (25 for BODY_25B).

    Returns:
        (K, 2) pixels (NaN where not found) and (K,) confidences (all 0 without a person).

    Raises:
        PoseDataError: unreadable file, invalid JSON, or a malformed ``people`` entry; the
            message names the file and the key.
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except OSError as err:
        raise PoseDataError(f'{path}: cannot read the OpenPose file: {err}') from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PoseDataError(f'{path}: not valid JSON: {err}') from None
    if not isinstance(document, dict) or not isinstance(document.get('people'), list):
        raise PoseDataError(f'{path}: missing the "people" list of an OpenPose keypoint file')
    best, best_score = None, -math.inf
    for index, person in enumerate(document['people']):
        keypoints = _person_keypoints(path, person, index, num_keypoints)
        if keypoints is None:
            continue
        score = float(np.nansum(np.clip(keypoints[:, 2], 0.0, None)))
        if score > best_score:
            best, best_score = keypoints, score
    pixels = np.full((num_keypoints, 2), np.nan)
    confidences = np.zeros(num_keypoints)
    if best is not None:
        found = np.all(np.isfinite(best), axis=1) & (best[:, 2] > 0.0)
        pixels[found] = best[found, :2]
        confidences[found] = best[found, 2]
    return pixels, confidences


def read_openpose_folder(folder: str | Path,
                         keypoint_names: Sequence[str] = BODY_25B_NAMES) -> OpenPoseSequence:
    """Read a folder of OpenPose JSON files, one per frame, in frame-number order.

    Args:
        folder: the folder (only ``*.json`` files are read).
        keypoint_names: the K keypoint names of the model (default BODY_25B).

    Returns:
        The sequence: (F, K, 2) pixels, (F, K) confidences and the F frame numbers.

    Raises:
        PoseDataError: missing folder, no JSON file, a file name without a frame number, two
            files with the same number, or a malformed file (see ``read_openpose_frame``).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise PoseDataError(f'{folder}: OpenPose folder not found')
    numbered = []
    for path in folder.glob('*.json'):
        match = _LAST_NUMBER.search(path.stem)
        if match is None:
            raise PoseDataError(f'{path}: no frame number in the file name')
        numbered.append((int(match.group(1)), path))
    if not numbered:
        raise PoseDataError(f'{folder}: no OpenPose .json file')
    numbered.sort()
    numbers = [n for n, _ in numbered]
    for (a, first), (b, second) in zip(numbered, numbered[1:], strict=False):
        if a == b:
            raise PoseDataError(f'{first} and {second}: both are frame {a}')
    names = tuple(keypoint_names)
    pixels = np.full((len(numbered), len(names), 2), np.nan)
    confidences = np.zeros((len(numbered), len(names)))
    for i, (_, path) in enumerate(numbered):
        pixels[i], confidences[i] = read_openpose_frame(path, len(names))
    for array in (pixels, confidences):
        array.setflags(write=False)
    frame_numbers = np.array(numbers, dtype=np.int64)
    frame_numbers.setflags(write=False)
    return OpenPoseSequence(pixels, confidences, frame_numbers, names)
