"""Run the in-process pipeline over a synthetic scene and score it against the ground truth.

Shared by the accuracy benchmark and the tests, so both measure the same thing.
"""

import time
from dataclasses import dataclass, replace

import numpy as np

from stereo_mocap.core.body.skeleton import Skeleton
from stereo_mocap.core.metrics import (
    NON_LEAF_JOINTS,
    count_swaps,
    coverage_pct,
    longest_all_lost_run,
    mean_error_mm,
    observable_rotation_errors_deg,
    position_errors_mm,
    reacquisition_delays,
    state_shares,
)
from stereo_mocap.core.pipeline import PipelineConfig, StereoPipeline
from stereo_mocap.core.scene.synthetic import GroundTruth, StereoFrame, SyntheticStereoScene
from stereo_mocap.core.skeleton.tracker import SkeletonTracker
from stereo_mocap.core.states import TrackState

# A marker counts as (re)appeared once this share of its blob is seen in both views: the
# detector refuses partly hidden blobs on purpose (their centroids are biased).
FULLY_VISIBLE = 0.95


@dataclass(frozen=True)
class SequenceRun:
    """Estimates and ground truth of one run, frame by frame (F frames, world frame, metres).

    Attributes:
        truth_points: (F, 16, 3) true joint positions.
        truth_rotations: (F, 16, 3, 3) true local rotations.
        truth_visible: (F, 16) bool, marker fully visible in both views (``FULLY_VISIBLE``).
        points: (F, 16, 3) estimated joint positions (NaN where LOST).
        states: (F, 16) ``TrackState`` of the estimates.
        rotations: (F, 16, 3, 3) estimated local rotations.
        dof_positions: (F, D) estimated joint angles, radians.
        seconds_per_frame: (F,) pipeline time per stereo pair (rendering excluded).
        warnings: every warning the reconstruction raised, with its frame index.
        skeleton: the true skeleton (for the observable-rotation metric).
        fps: the scene's frame rate, frames per second (None if unknown: durations in
            seconds are then NaN).
        frame_indices: (F,) the scene frame index of each row (the one ``warnings`` give),
            None if unknown; rows and frame indices differ when frames were left out.
    """

    truth_points: np.ndarray
    truth_rotations: np.ndarray
    truth_visible: np.ndarray
    points: np.ndarray
    states: np.ndarray
    rotations: np.ndarray
    dof_positions: np.ndarray
    seconds_per_frame: np.ndarray
    warnings: tuple[tuple[int, str], ...]
    skeleton: Skeleton
    fps: float | None = None
    frame_indices: np.ndarray | None = None


@dataclass(frozen=True)
class Scores:
    """Headline accuracy of one run.

    Attributes:
        mpjpe_mean_mm, mpjpe_p95_mm: joint position error over joint-frames with an estimate
            (TRACKED or PREDICTED), millimetres.
        mpjpe_tracked_mm, mpjpe_predicted_mm: mean joint position error of the TRACKED and of
            the PREDICTED joint-frames alone, millimetres (NaN when there are none).
        angle_rmse_deg: RMS error of the local rotations of the non-leaf joints (the pelvis
            orientation included), degrees, over joint-frames with an estimate; a twist that
            point markers cannot observe (about a straight limb, or the neck) is left out
            (``metrics.observable_rotation_errors_deg``).
        tracked_pct, predicted_pct, lost_pct: shares of joint-frames per state.
        coverage_pct: share of joint-frames with an estimate (TRACKED or PREDICTED), percent.
        swaps: left/right swap events.
        reacquisition_mean_frames, reacquisition_max_frames: frames from a marker's
            reappearance (fully visible in both views again) to TRACKED; NaN when nothing
            reappeared.
        reappearances: number of reappearance events.
        ms_per_frame: mean pipeline time per stereo pair, milliseconds.
        longest_all_lost_frames: the longest run of frames with all 16 joints LOST.
        longest_all_lost_s: the same in seconds (NaN when the run's frame rate is unknown).
        ms_per_frame_median, ms_per_frame_p99: median and 99th percentile of the pipeline
            time per stereo pair, milliseconds.
    """

    mpjpe_mean_mm: float
    mpjpe_p95_mm: float
    angle_rmse_deg: float
    tracked_pct: float
    predicted_pct: float
    lost_pct: float
    swaps: int
    reacquisition_mean_frames: float
    reacquisition_max_frames: float
    reappearances: int
    ms_per_frame: float
    coverage_pct: float = float('nan')
    mpjpe_tracked_mm: float = float('nan')
    mpjpe_predicted_mm: float = float('nan')
    longest_all_lost_frames: int = 0
    longest_all_lost_s: float = float('nan')
    ms_per_frame_median: float = float('nan')
    ms_per_frame_p99: float = float('nan')


def render_frames(scene: SyntheticStereoScene, frames=None) -> list[StereoFrame]:
    """Render a scene's frames (all, or the given indices) once, to run several configs on."""
    indices = range(scene.num_frames) if frames is None else frames
    return [scene.frame(index) for index in indices]


def fully_visible_in_both(truth: GroundTruth) -> np.ndarray:
    """(16,) bool: each marker at least ``FULLY_VISIBLE`` seen in both views."""
    return ((truth.visible_fraction_left >= FULLY_VISIBLE)
            & (truth.visible_fraction_right >= FULLY_VISIBLE))


def run_scene(scene: SyntheticStereoScene, config: PipelineConfig | None = None,
              frames: list[StereoFrame] | None = None) -> SequenceRun:
    """Run a fresh pipeline over a scene (or over frames already rendered from it)."""
    pipeline = StereoPipeline(scene.rig, (scene.world_from_left, scene.left_position), config)
    truth_points, truth_rotations, truth_visible = [], [], []
    points, states, rotations, dofs, seconds, warnings = [], [], [], [], [], []
    frames = render_frames(scene) if frames is None else frames
    for frame in frames:
        started = time.perf_counter()
        result = pipeline.process(frame.truth.stamp_s, frame.left_image, frame.right_image)
        seconds.append(time.perf_counter() - started)
        truth_points.append(frame.truth.joints_world)
        truth_rotations.append(frame.truth.local_rotations)
        truth_visible.append(fully_visible_in_both(frame.truth))
        points.append(result.reconstruction.points_world)
        states.append(result.reconstruction.states)
        rotations.append(result.pose.local_rotations)
        dofs.append(result.pose.dof_positions)
        warnings.extend((frame.truth.frame_index, text)
                        for text in result.reconstruction.warnings)
    return SequenceRun(np.stack(truth_points), np.stack(truth_rotations),
                       np.stack(truth_visible), np.stack(points), np.stack(states),
                       np.stack(rotations), np.stack(dofs), np.asarray(seconds),
                       tuple(warnings), scene.skeleton, fps=scene.fps,
                       frame_indices=np.array([f.truth.frame_index for f in frames]))


def score(run: SequenceRun) -> Scores:
    """Score a run against its ground truth."""
    errors = position_errors_mm(run.points, run.truth_points)
    estimated = run.states != TrackState.LOST
    joint_errors = errors[estimated & np.isfinite(errors)]
    angle_errors = observable_rotation_errors_deg(run.rotations, run.truth_rotations,
                                                  run.skeleton)
    non_leaf = list(NON_LEAF_JOINTS)
    angles = angle_errors[:, non_leaf][estimated[:, non_leaf]]
    shares = state_shares(run.states)
    delays = reacquisition_delays(run.truth_visible, run.states)
    all_lost = longest_all_lost_run(run.states)
    milliseconds = 1000.0 * np.asarray(run.seconds_per_frame, dtype=np.float64)
    nan = float('nan')
    return Scores(
        mpjpe_mean_mm=float(np.mean(joint_errors)) if joint_errors.size else nan,
        mpjpe_p95_mm=float(np.percentile(joint_errors, 95)) if joint_errors.size else nan,
        angle_rmse_deg=float(np.sqrt(np.mean(angles ** 2))) if angles.size else nan,
        tracked_pct=shares.tracked, predicted_pct=shares.predicted, lost_pct=shares.lost,
        swaps=count_swaps(np.where(estimated[..., None], run.points, np.nan), run.truth_points),
        reacquisition_mean_frames=float(delays.mean()) if delays.size else nan,
        reacquisition_max_frames=float(delays.max()) if delays.size else nan,
        reappearances=int(delays.size),
        ms_per_frame=float(np.mean(milliseconds)) if milliseconds.size else nan,
        coverage_pct=coverage_pct(run.points, run.states),
        mpjpe_tracked_mm=mean_error_mm(errors, run.states, TrackState.TRACKED),
        mpjpe_predicted_mm=mean_error_mm(errors, run.states, TrackState.PREDICTED),
        longest_all_lost_frames=all_lost,
        longest_all_lost_s=all_lost / run.fps if run.fps else nan,
        ms_per_frame_median=float(np.median(milliseconds)) if milliseconds.size else nan,
        ms_per_frame_p99=float(np.percentile(milliseconds, 99)) if milliseconds.size else nan)


def after_frame(run: SequenceRun, first: int) -> SequenceRun:
    """The part of a run from scene frame ``first`` on (to score what follows a gap)."""
    if run.frame_indices is None:
        raise ValueError('after_frame needs the run\'s frame_indices')
    rows = slice(int(np.searchsorted(run.frame_indices, first)), None)
    return replace(run, truth_points=run.truth_points[rows],
                   truth_rotations=run.truth_rotations[rows],
                   truth_visible=run.truth_visible[rows], points=run.points[rows],
                   states=run.states[rows], rotations=run.rotations[rows],
                   dof_positions=run.dof_positions[rows],
                   seconds_per_frame=run.seconds_per_frame[rows],
                   warnings=tuple((f, w) for f, w in run.warnings if f >= first),
                   frame_indices=run.frame_indices[rows])


@dataclass(frozen=True)
class CoreCost:
    """Time per stereo frame of the skeleton tracker alone (the LK trackers' work excluded).

    Attributes:
        median_ms, p99_ms: median and 99th percentile, milliseconds.
    """

    median_ms: float
    p99_ms: float


def core_cost(scene: SyntheticStereoScene, frames: list[StereoFrame],
              config: PipelineConfig | None = None) -> CoreCost:
    """Time the skeleton tracker on recorded tracker observations.

    The pipeline runs once to record the two LK trackers' observations (driven by the
    tracker's hints); a fresh skeleton tracker then replays them alone, so the figure is the
    per-frame core's own cost on whatever machine runs this.
    """
    config = config or PipelineConfig()
    world = (scene.world_from_left, scene.left_position)
    pipeline = StereoPipeline(scene.rig, world, config)
    observations = []
    for frame in frames:
        result = pipeline.process(frame.truth.stamp_s, frame.left_image, frame.right_image)
        observations.append((frame.truth.stamp_s, result.left, result.right))
    tracker = SkeletonTracker(scene.rig, world, config.skeleton)
    seconds = []
    for stamp, left, right in observations:
        started = time.perf_counter()
        tracker.update(stamp, left, right)
        seconds.append(time.perf_counter() - started)
    ms = 1000.0 * np.asarray(seconds)
    return CoreCost(float(np.median(ms)), float(np.percentile(ms, 99)))
