"""The whole method in one process: two trackers -> reconstruction -> joint-angle solver.

These are the same core objects the ROS nodes call (``lk_tracker`` wraps a ``MarkerTracker``,
``triangulator`` a ``StereoReconstructor``, ``skeleton_solver`` a ``JointAngleSolver``), so
offline processing, the benchmarks and the live graph cannot drift apart. The hint loop is
the graph's too: the hints the reconstruction computes from frame t reach the trackers with
frame t + 1.
"""

from dataclasses import dataclass, field

import numpy as np

from stereo_mocap.core.body.joint_angles import JointAngleSolver, SkeletonPose
from stereo_mocap.core.body.skeleton import Skeleton
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.reconstruction import (
    ReconstructionConfig,
    ReconstructionResult,
    StereoReconstructor,
)
from stereo_mocap.core.skeleton.tracker import SkeletonTracker, SkeletonTrackerConfig
from stereo_mocap.core.tracking.lk_tracker import MarkerTracker, TrackerConfig
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation


@dataclass(frozen=True)
class PipelineConfig:
    """Configuration of the in-process pipeline (the same objects as the nodes' parameters).

    Attributes:
        tracker: both trackers' configuration.
        model: 'skeleton' (the skeleton tracker) or 'points' (per-joint reconstruction).
        skeleton: the skeleton tracker's configuration.
        reconstruction: the per-joint reconstruction's configuration.
    """

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    model: str = 'skeleton'
    skeleton: SkeletonTrackerConfig = field(default_factory=SkeletonTrackerConfig)
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)


@dataclass(frozen=True)
class PipelineFrame:
    """Everything computed for one stereo pair.

    Attributes:
        stamp_s: capture time, seconds.
        left, right: the trackers' observations.
        reconstruction: 3D joints, states, diagnostics and hints.
        pose: root pose and joint angles (always finite: lost joints hold their angles).
    """

    stamp_s: float
    left: ViewObservation
    right: ViewObservation
    reconstruction: ReconstructionResult
    pose: SkeletonPose


class StereoPipeline:
    """Trackers, reconstruction and solver wired as in the node graph.

    Args:
        rig: the calibrated stereo pair.
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world frame (z up).
        config: tunables.
        skeleton: the solver's skeleton before this person's bone lengths are measured
            (default: proportions for the reconstruction's ``body_height_m``).
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray],
                 config: PipelineConfig | None = None, skeleton: Skeleton | None = None):
        self.config = config or PipelineConfig()
        self.rig = rig
        self.trackers = (MarkerTracker(self.config.tracker), MarkerTracker(self.config.tracker))
        if self.config.model == 'skeleton':
            self.reconstructor = SkeletonTracker(rig, world_from_left, self.config.skeleton)
        else:
            self.reconstructor = StereoReconstructor(rig, world_from_left,
                                                     self.config.reconstruction)
        self._default_skeleton = skeleton or Skeleton.from_height(
            self.config.reconstruction.body_height_m)
        self.solver = JointAngleSolver(self._default_skeleton)
        self._hints = (MarkerHints.none(), MarkerHints.none())
        self._person_skeleton_set = False

    def reset(self) -> None:
        """Start again: trackers, reconstruction and solver forget everything."""
        for tracker in self.trackers:
            tracker.reset()
        self.reconstructor.reset()
        self.solver = JointAngleSolver(self._default_skeleton)
        self._hints = (MarkerHints.none(), MarkerHints.none())
        self._person_skeleton_set = False

    def process(self, stamp_s: float, left_image: np.ndarray,
                right_image: np.ndarray) -> PipelineFrame:
        """Run one stereo pair through the pipeline.

        Args:
            stamp_s: capture stamp of the pair, seconds.
            left_image: (H, W) uint8 mono8 left image.
            right_image: (H, W) uint8 mono8 right image.

        Returns:
            The frame's observations, reconstruction and pose.
        """
        left = self.trackers[0].update(left_image, self._hints[0])
        right = self.trackers[1].update(right_image, self._hints[1])
        reconstruction = self.reconstructor.update(stamp_s, left, right)
        self._hints = (reconstruction.hints_left, reconstruction.hints_right)
        if isinstance(self.reconstructor, SkeletonTracker):
            # One owner of the person's geometry: the solver measures angles on the
            # skeleton the tracker fits.
            if self.solver.skeleton is not self.reconstructor.skeleton:
                self.solver.skeleton = self.reconstructor.skeleton
        elif not self._person_skeleton_set and self.reconstructor.bone_lengths_ready:
            # Once this person's bones are measured, the solver uses them (held from then on).
            self.solver.skeleton = self.reconstructor.person_skeleton(self._default_skeleton)
            self._person_skeleton_set = True
        pose = self.solver.solve(reconstruction.points_world, reconstruction.states)
        return PipelineFrame(stamp_s, left, right, reconstruction, pose)
