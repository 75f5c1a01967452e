"""Global re-search of the pose when the tracked one cannot be trusted.

Frame-to-frame tracking only looks near the prediction. After a gap in the input (a camera or
its tracker restarted, frames dropped) the person may have turned or walked on; going on from
the last pose then labels the markers of a turned body with the joints of an unturned one,
and the labels stay wrong (measured: a 1.3 s gap in the middle of the 360 deg turn left the
tracked joints 20 cm off for the rest of the clip). The start-pose labelling only helps if
the person happens to stand in the A-pose again.

So the search tries the root yaw (``yaw_steps`` headings about the vertical) with the body
otherwise as last seen, each hypothesis moved so that its joints' centre sits on the centre
of the markers triangulated from both views. Each is refined by a few rounds of "assign each
view's blobs to the projected joints (the LK trackers' labels as evidence), then fit the
pose" (``assignment``, ``fit``), with a wide prior, and scored by the markers it explains
(residual under ``inlier_px`` in a view).

The tracker searches after a gap, and while tracking when blobs are left to no joint frame
after frame (``free_blobs``, ``free_frames``): a limb folded onto the wrong markers, a body
turned under the model. Tracking near the prediction cannot undo such labels; measured on
CMU 01_01, a wrist sat on its elbow's marker for a second, its own marker unclaimed in both
views. Then only headings near the tracked one are tried (``tracked_turn_deg``): the body
was tracked until a few frames ago.

One frame does not decide: the best hypotheses are followed as rival trackers
(``rivalry``); left and right within a heading are the left/right evidence's
(``hypotheses``).
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.skeleton.assignment import AssignmentConfig, assign_view
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import BodyPose, FitConfig, FitResult, fit_pose
from stereo_mocap.core.skeleton.kinematics import (
    NUM_PARAMS,
    ROOT_POS,
    ROOT_ROT,
    BodyKinematics,
    rotation_from_vector,
)
from stereo_mocap.core.tunables import tunable


@dataclass(frozen=True)
class SearchConfig:
    """Tunables of the global re-search.

    Attributes:
        yaw_steps: headings tried, evenly spaced over 360 deg (1: only the last heading).
        rounds: assign-and-fit rounds per heading.
        gate_px: a blob farther than this from a joint's projection is not assigned to it,
            ideal pixels.
        inlier_px: a marker within this of its fitted joint counts as explained, pixels.
        position_sigma_m, rotation_sigma_rad, angle_sigma_rad: the prior's standard
            deviations about each hypothesis (wide: the hypothesis is a guess).
        min_markers: a heading that explains fewer marker-views than this is dropped.
        rivals: how many hypotheses (the best first) the tracker follows besides its own
            pose (``rivalry``).
        rival_frames: for how many frames the rivals are followed before the evidence
            decides.
        heading_cost: evidence (marker-views per frame) a rival must give per radian of
            its turn from the pose searched about.
        min_gain: after a search while tracking, a rival replaces the tracked pose only if
            its evidence beats it by more than this many marker-views per frame.
        free_blobs, free_frames: the search runs while tracking when at least
            ``free_blobs`` blobs (both views together) are left to no joint for
            ``free_frames`` consecutive frames ...
        cooldown_s: ... and the last search is at least this long ago, seconds (doubled
            for each further search in a row that found nothing better, up to 8 times: a
            reflection no joint can take must not cost a search every second).
        tracked_turn_deg: that search only tries headings within this of the tracked one,
            degrees; after one that found nothing better, while blobs stay free, the next
            tries every heading.
    """

    yaw_steps: int = tunable(
        8, 'headings tried, evenly spaced over 360 deg (1: only the last heading)')
    rounds: int = tunable(3, 'assign-and-fit rounds per heading')
    gate_px: float = tunable(
        40.0, "a blob farther than this from a joint's projection is not assigned to it, ideal "
        'pixels')
    inlier_px: float = tunable(
        3.0, 'a marker within this of its fitted joint counts as explained', 'px')
    position_sigma_m: float = tunable(
        0.5, "the prior's standard deviations about each hypothesis (wide: the hypothesis is a "
        'guess)')
    rotation_sigma_rad: float = tunable(
        1.0, "the prior's standard deviations about each hypothesis (wide: the hypothesis is a "
        'guess)')
    angle_sigma_rad: float = tunable(
        1.5, "the prior's standard deviations about each hypothesis (wide: the hypothesis is a "
        'guess)')
    min_markers: int = tunable(
        10, 'a heading that explains fewer marker-views than this is dropped')
    rivals: int = tunable(
        2, 'how many hypotheses (the best first) the tracker follows besides its own pose '
        '(``rivalry``)')
    rival_frames: int = tunable(
        10, 'for how many frames the rivals are followed before the evidence decides')
    heading_cost: float = tunable(
        1.0, 'evidence (marker-views per frame) a rival must give per radian of its turn from '
        'the pose searched about')
    min_gain: float = tunable(
        1.0, 'after a search while tracking, a rival replaces the tracked pose only if its '
        'evidence beats it by more than this many marker-views per frame')
    free_blobs: int = tunable(
        2, 'the search runs while tracking when at least ``free_blobs`` blobs (both views '
        'together) are left to no joint for ``free_frames`` consecutive frames ...')
    free_frames: int = tunable(
        5, 'the search runs while tracking when at least ``free_blobs`` blobs (both views '
        'together) are left to no joint for ``free_frames`` consecutive frames ...')
    cooldown_s: float = tunable(
        1.0, '... and the last search is at least this long ago, seconds (doubled for each '
        'further search in a row that found nothing better, up to 8 times: a reflection no joint '
        'can take must not cost a search every second)')
    tracked_turn_deg: float = tunable(
        45.0, 'that search only tries headings within this of the tracked one, degrees; after '
        'one that found nothing better, while blobs stay free, the next tries every heading')

    def __post_init__(self):
        if min(self.yaw_steps, self.rounds, self.min_markers, self.rival_frames) < 1:
            raise StereoMocapError('skeleton.search: yaw_steps, rounds, min_markers and '
                                   'rival_frames must be at least 1')
        if min(self.free_blobs, self.free_frames) < 1:
            raise StereoMocapError('skeleton.search: free_blobs and free_frames must be at '
                                   'least 1')
        if not (self.gate_px > 0 and self.inlier_px > 0 and 0 < self.tracked_turn_deg <= 180):
            raise StereoMocapError('skeleton.search: gate_px and inlier_px must be positive, '
                                   'tracked_turn_deg in (0, 180]')
        if not (self.min_gain >= 0 and self.cooldown_s >= 0 and self.heading_cost >= 0):
            raise StereoMocapError('skeleton.search: min_gain, cooldown_s and heading_cost '
                                   'must be >= 0')


@dataclass(frozen=True)
class SearchResult:
    """One heading's hypothesis.

    Attributes:
        fit: its final fit.
        explained: marker-views within ``inlier_px`` of their fitted joints.
        yaw_rad: the heading change that found it, radians.
    """

    fit: FitResult
    explained: int
    yaw_rad: float


def explained_markers(fit: FitResult, config: SearchConfig) -> int:
    """Marker-views of a fit within ``inlier_px`` of their fitted joints: a hypothesis's score."""
    return int(np.count_nonzero(fit.residuals_px <= config.inlier_px))


def search_pose(kinematics: BodyKinematics, views: CameraViews, candidates: list[np.ndarray],
                lk_joints: list[np.ndarray], markers: np.ndarray, last: BodyPose,
                limits: np.ndarray, fit: FitConfig, assignment: AssignmentConfig,
                config: SearchConfig, max_turn_rad: float = np.pi) -> list[SearchResult]:
    """Search the root heading for poses that explain the markers.

    Args:
        kinematics: the person's forward kinematics.
        views: the cameras (two: assignments are per view).
        candidates: per view, (M_v, 2) ideal pixels of the blobs.
        lk_joints: per view, (M_v,) the joint the view's LK tracker followed onto each blob,
            -1 for none (its labels are evidence here as in tracking).
        markers: (K, 3) blob pairs triangulated from both views (any labels), metres,
            world frame; their centre places each hypothesis.
        last: the last trusted pose.
        limits: (21, 2) joint-angle limits, radians.
        fit: the fit's tunables.
        assignment: the assignment's tunables (its null cost).
        config: the search's tunables.
        max_turn_rad: only headings within this of the last pose's are tried, radians.

    Returns:
        The headings' hypotheses that explain at least ``min_markers`` marker-views, the
        most explaining first (ties: the lower robust cost).
    """
    sigma = np.full(NUM_PARAMS, config.angle_sigma_rad)
    sigma[ROOT_POS] = config.position_sigma_m
    sigma[ROOT_ROT] = config.rotation_sigma_rad
    gates = np.full(NUM_JOINTS, config.gate_px)
    found = []
    for step in range(config.yaw_steps):
        yaw = 2.0 * np.pi * step / config.yaw_steps
        if abs(np.angle(np.exp(1j * yaw))) > max_turn_rad + 1e-9:
            continue
        pose = BodyPose(last.root_position,
                        rotation_from_vector(np.array([0.0, 0.0, yaw])) @ last.root_rotation,
                        last.dofs)
        if len(markers):
            positions, _ = kinematics.forward(pose.root_position, pose.root_rotation,
                                              pose.dofs)
            shift = markers.mean(axis=0) - positions.mean(axis=0)
            pose = BodyPose(pose.root_position + shift, pose.root_rotation, pose.dofs)
        hypothesis = pose
        result = None
        for _ in range(config.rounds):
            positions, _ = kinematics.forward(pose.root_position, pose.root_rotation,
                                              pose.dofs)
            pixels, depth = views.project(positions)
            assigned = np.full((2, NUM_JOINTS), -1, dtype=np.intp)
            measured = np.full((2, NUM_JOINTS, 2), np.nan)
            for v in range(2):
                usable = depth[v] > fit.min_depth_m
                labels = assign_view(pixels[v], gates, candidates[v], lk_joints[v], usable,
                                     np.zeros(NUM_JOINTS, dtype=bool), assignment)
                assigned[v] = labels.candidate
                rows = assigned[v] >= 0
                measured[v, rows] = candidates[v][assigned[v, rows]]
            result = fit_pose(kinematics, views, measured, (assigned >= 0).astype(float),
                              pose, hypothesis, sigma, limits, fit)
            pose = result.pose
        explained = explained_markers(result, config)
        if explained >= config.min_markers:
            found.append(SearchResult(result, explained, yaw))
    return sorted(found, key=lambda h: (-h.explained, h.fit.cost))


class SearchSchedule:
    """When the search runs while tracking: blobs no joint explains, frame after frame.

    Such blobs say the labels may have gone wrong (a limb folded onto the wrong markers, a
    body turned under the model) where tracking near the prediction cannot undo them. The
    search runs after ``free_frames`` such frames, at most once per ``cooldown_s``, doubled
    for each search in a row that found nothing better (up to 8 times: a reflection no joint
    can take must not cost a search every second); after such a search it tries every
    heading (``wide``).

    Args:
        config: the search's tunables.
    """

    def __init__(self, config: SearchConfig):
        self._config = config
        self.free_frames = 0          # consecutive frames with blobs no joint explains
        self.last_search_s = -np.inf
        self.fruitless = 0            # searches in a row that found nothing better

    def count(self, free_blobs: int) -> None:
        """Add a fitted frame that left ``free_blobs`` blobs (both views) to no joint."""
        self.free_frames = self.free_frames + 1 if free_blobs >= self._config.free_blobs else 0
        if not self.free_frames:
            self.fruitless = 0

    def due(self, stamp_s: float) -> bool:
        """Whether a search should run at this frame."""
        backoff = 2.0 ** min(max(self.fruitless - 1, 0), 3)
        return (self.free_frames >= self._config.free_frames
                and stamp_s - self.last_search_s >= self._config.cooldown_s * backoff)

    @property
    def wide(self) -> bool:
        """Whether the next search tries every heading (the last found nothing better)."""
        return self.fruitless > 0

    def started(self, stamp_s: float) -> None:
        """A search ran at ``stamp_s``."""
        self.free_frames, self.last_search_s = 0, stamp_s

    def found_nothing(self) -> None:
        """The last search found no pose better than the tracked one."""
        self.fruitless += 1
