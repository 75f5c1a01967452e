"""The skeleton tracker's tunables, one dataclass per part and their sum.

Every field has a default; the triangulator node exposes each as a ``skeleton.<part>.<name>``
parameter (``config/stereo_mocap.yaml`` lists them).
"""

from dataclasses import dataclass, field

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.skeleton.assignment import AssignmentConfig
from stereo_mocap.core.skeleton.fit import FitConfig
from stereo_mocap.core.skeleton.hypotheses import HypothesesConfig
from stereo_mocap.core.skeleton.initialise import InitialiseConfig
from stereo_mocap.core.skeleton.motion import MotionConfig
from stereo_mocap.core.skeleton.offsets import OffsetConfig
from stereo_mocap.core.skeleton.person import PersonCalibrationConfig
from stereo_mocap.core.skeleton.reacquire import ReacquireConfig
from stereo_mocap.core.skeleton.search import SearchConfig
from stereo_mocap.core.tunables import tunable


@dataclass(frozen=True)
class SkeletonTrackerConfig:
    """Tunables of the skeleton tracker.

    Attributes:
        fit, motion, assignment, initialise, person, reacquire, hypotheses, offsets, search:
            the parts' tunables.
        body_height_m: prior body height before labelling measures the person, metres.
        max_residual_px: a marker farther than this from its fitted joint is an outlier.
        seed_below_px: the fit from the triangulated seed is tried only when the fit from
            the prediction leaves a marker farther than this from its joint, pixels.
        predicted_timeout_s: a joint the body hides in both views is LOST after this long.
        unexplained_timeout_s: a joint unseen in both views that the body does not hide
            (the model lost its marker) is LOST after this long (0: at once).
        max_predicted_sigma_m: a joint not measured in both views is LOST while the fit fixes
            its position worse than this (its standard deviation, ``uncertainty``), metres.
        lost_min_joints: tracking is lost when fewer joints than this have a marker ...
        lost_after_frames: ... for this many consecutive frames (then re-initialise).
        restart_gap_s: a pair this long after the previous one starts afresh (labelling,
            or the last pose without velocity when the pose cannot be labelled), seconds.
        start_prior_factor: the prior's sigmas are this much wider on the first frame.
    """

    fit: FitConfig = field(default_factory=FitConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    assignment: AssignmentConfig = field(default_factory=AssignmentConfig)
    initialise: InitialiseConfig = field(default_factory=InitialiseConfig)
    person: PersonCalibrationConfig = field(default_factory=PersonCalibrationConfig)
    reacquire: ReacquireConfig = field(default_factory=ReacquireConfig)
    hypotheses: HypothesesConfig = field(default_factory=HypothesesConfig)
    offsets: OffsetConfig = field(default_factory=OffsetConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    body_height_m: float = tunable(
        1.75, 'prior body height before labelling measures the person', 'm')
    max_residual_px: float = tunable(
        8.0, 'a marker farther than this from its fitted joint is an outlier')
    seed_below_px: float = tunable(
        1.0, 'the fit from the triangulated seed is tried only when the fit from the prediction '
        'leaves a marker farther than this from its joint', 'px')
    predicted_timeout_s: float = tunable(
        1.0, 'a joint the body hides in both views is LOST after this long')
    unexplained_timeout_s: float = tunable(
        0.0, 'a joint unseen in both views that the body does not hide (the model lost its '
        'marker) is LOST after this long (0: at once)')
    max_predicted_sigma_m: float = tunable(
        0.03, 'a joint not measured in both views is LOST while the fit fixes its position '
        'worse than this (its standard deviation)', 'm')
    lost_min_joints: int = tunable(
        5, 'tracking is lost when fewer joints than this have a marker ...')
    lost_after_frames: int = tunable(
        8, '... for this many consecutive frames (then re-initialise)')
    restart_gap_s: float = tunable(
        0.3, 'a pair this long after the previous one starts afresh (labelling, or the last pose '
        'without velocity when the pose cannot be labelled)', 's')
    start_prior_factor: float = tunable(
        4.0, "the prior's sigmas are this much wider on the first frame")

    def __post_init__(self):
        if not (self.max_residual_px > 0 and self.predicted_timeout_s > 0
                and self.max_predicted_sigma_m > 0):
            raise StereoMocapError('max_residual_px, predicted_timeout_s and '
                                   'max_predicted_sigma_m must be positive')
        if not self.unexplained_timeout_s >= 0:
            raise StereoMocapError('unexplained_timeout_s must be >= 0')
        if not 1 <= self.lost_min_joints <= NUM_JOINTS or self.lost_after_frames < 1:
            raise StereoMocapError('lost_min_joints must be 1-16, lost_after_frames >= 1')
