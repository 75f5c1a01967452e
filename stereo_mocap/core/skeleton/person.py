"""The person model: this person's skeleton, calibrated in the start pose and then held.

One owner for the person's geometry: the skeleton tracker fits with it, the joint-angle solver
measures angles against it, and the node graph publishes it once (latched).

Calibration. While the person holds the start pose, every frame whose joints are measured in
both views gives one sample of each segment: for the torso (the pelvis's children: chest and
hips; the chest's: neck and shoulders) the full offset vector in the parent's fitted frame,
because real torsos differ from the default proportions in shape, not just in size; for the
head and the limbs the length only (their direction is what the joint angles move). Until a
segment has ``frames`` samples the skeleton is provisional: the trimmed mean of the samples so
far (``trim`` of them cut at each end, per component), recomputed every frame, so the fit uses
this person's size from the first labelled frame on. Then the value is held for the session.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, PARENTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tunables import tunable

J = JOINT_INDEX
# Segments whose whole offset vector is calibrated (rigid torso), the rest by length only.
TORSO_SEGMENTS = frozenset(J[n] for n in ('chest', 'r_hip', 'l_hip', 'neck', 'r_shoulder',
                                          'l_shoulder'))


@dataclass(frozen=True)
class PersonCalibrationConfig:
    """Tunables of the start-pose calibration.

    Attributes:
        frames: samples per segment before its value is fixed.
        trim: share of the samples cut at each end before averaging (0.2 = 20 %).
        max_relative_change: a calibrated limb or head length differing from the prior by
            more than this share is refused (a mislabelled marker, not a person): the prior
            is kept.
        max_torso_change_m: the same for a torso offset, as the distance between the
            calibrated and the prior vector, metres. Absolute, because where a marker set
            puts its torso joints differs by more than any share of the short torso
            segments: the CMU run's pelvis joint is 19 cm above its hip joints, twice the
            default's pelvis-hip offset.
        max_frames: after this many frames offered the calibration ends whatever it has: a
            segment with fewer samples keeps their trimmed mean (or the prior without any),
            so a marker hidden through the start pose does not keep the person changing.
    """

    frames: int = tunable(20, 'samples per segment before its value is fixed')
    max_frames: int = tunable(
        90, 'after this many frames offered the calibration ends whatever it has: a segment with '
        'fewer samples keeps their trimmed mean (or the prior without any), so a marker hidden '
        'through the start pose does not keep the person changing')
    trim: float = tunable(
        0.2, 'share of the samples cut at each end before averaging (0.2 = 20 %)')
    max_relative_change: float = tunable(
        0.4, 'a calibrated limb or head length differing from the prior by more than this share '
        'is refused (a mislabelled marker, not a person): the prior is kept')
    max_torso_change_m: float = tunable(
        0.2, 'the same for a torso offset, as the distance between the calibrated and the prior '
        'vector, metres. Absolute, because where a marker set puts its torso joints differs by '
        "more than any share of the short torso segments: the CMU run's pelvis joint is 19 cm "
        "above its hip joints, twice the default's pelvis-hip offset")

    def __post_init__(self):
        if int(self.frames) != self.frames or self.frames < 1:
            raise StereoMocapError(f'calibration frames must be >= 1, got {self.frames!r}')
        if not 0.0 <= self.trim < 0.5:
            raise StereoMocapError(f'calibration trim must be in [0, 0.5), got {self.trim!r}')


def trimmed_mean(samples: np.ndarray, trim: float) -> np.ndarray:
    """Mean of (N, ...) samples over axis 0 after cutting ``trim`` of them at each end."""
    ordered = np.sort(samples, axis=0)
    cut = int(np.floor(trim * ordered.shape[0]))
    kept = ordered[cut:ordered.shape[0] - cut] if ordered.shape[0] > 2 * cut else ordered
    return kept.mean(axis=0)


class PersonModel:
    """The person's skeleton: a prior until calibrated in the start pose, then held.

    Args:
        prior: the skeleton to start from (default proportions at a body height).
        config: calibration tunables.
    """

    def __init__(self, prior: Skeleton, config: PersonCalibrationConfig | None = None):
        self.prior = prior
        self.config = config or PersonCalibrationConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the calibration: back to the prior."""
        self.skeleton = self.prior
        self._samples: list[list[np.ndarray]] = [[] for _ in range(NUM_JOINTS)]
        self._fixed = np.zeros(NUM_JOINTS, dtype=bool)
        self._fixed[0] = True
        self._offered = 0
        self.version = 0   # increments whenever ``skeleton`` changes

    @property
    def measured(self) -> np.ndarray:
        """(16,) bool: segments (by child joint) with at least one sample (the root: True)."""
        return np.array([j == 0 or bool(self._samples[j]) for j in range(NUM_JOINTS)])

    @property
    def calibrated(self) -> bool:
        """Whether every segment's value is fixed."""
        return bool(np.all(self._fixed))

    def start_from(self, labelled: Skeleton, points: np.ndarray, frames: np.ndarray) -> None:
        """Calibrate afresh about the skeleton the labelling measured in its frame.

        Args:
            labelled: the skeleton the labelling scaled to the person; the new prior.
            points: (16, 3) the labelled frame's joints, metres, world frame (NaN: none).
            frames: (16, 3, 3) the labelled pose's joint frames in the world.
        """
        self.prior = labelled
        self.reset()
        self.add_frame(points, np.all(np.isfinite(points), axis=1), frames)

    def add_frame(self, points: np.ndarray, measured: np.ndarray, frames: np.ndarray) -> None:
        """Add one frame of measured joints.

        Args:
            points: (16, 3) joints triangulated from both views, metres, world frame.
            measured: (16,) bool, which rows are measured.
            frames: (16, 3, 3) the fitted joint frames in the world (for torso offsets).
        """
        if self.calibrated:
            return
        self._offered += 1
        for j in range(1, NUM_JOINTS):
            parent = PARENTS[j]
            if self._fixed[j] or not (measured[j] and measured[parent]):
                continue
            vector = points[j] - points[parent]
            sample = (frames[parent].T @ vector if j in TORSO_SEGMENTS
                      else np.array([np.linalg.norm(vector)]))
            self._samples[j].append(sample)
            if len(self._samples[j]) >= self.config.frames:
                self._fixed[j] = True
        if self._offered >= self.config.max_frames:
            self._fixed[:] = True
        self.skeleton = self._calibrated_skeleton()
        self.version += 1

    def _calibrated_skeleton(self) -> Skeleton:
        offsets = np.array(self.prior.offsets)
        for j in range(1, NUM_JOINTS):
            if not self._samples[j]:
                continue
            value = trimmed_mean(np.array(self._samples[j]), self.config.trim)
            prior = offsets[j]
            prior_length = float(np.linalg.norm(prior))
            candidate = value if j in TORSO_SEGMENTS else prior / prior_length * value[0]
            if j in TORSO_SEGMENTS:
                plausible = np.linalg.norm(candidate - prior) <= self.config.max_torso_change_m
            else:
                plausible = (abs(value[0] - prior_length)
                             <= self.config.max_relative_change * prior_length)
            if plausible:
                offsets[j] = candidate
        pelvis_height = self.prior.pelvis_height * (
            float(np.sum(np.linalg.norm(offsets[[J['r_hip'], J['r_knee'], J['r_ankle']]],
                                        axis=1)))
            / float(np.sum(self.prior.bone_lengths[[J['r_hip'], J['r_knee'], J['r_ankle']]])))
        return Skeleton(offsets=offsets, pelvis_height=pelvis_height)
