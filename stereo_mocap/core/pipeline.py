"""The whole method in one process: two trackers -> reconstruction -> joint-angle solver.

These are the same core objects the ROS nodes call, with the same per-frame logic between
them, so offline processing, the benchmarks and the live graph cannot drift apart:

- ``lk_tracker`` wraps a ``MarkerTracker`` behind a ``sync.HintGate``: each image is tracked
  with the hints computed from the pair before it (hints of pair t go with pair t + 1), which
  the tracker carries to the image's stamp; a late or duplicate image is dropped, a stamp
  jumping back more than `reset_jump_s` resets the tracker (``sync.StampOrder``).
- ``triangulator`` pairs the trackers' observations with a ``sync.StampPairer`` and runs the
  skeleton tracker (``core.skeleton.tracker.SkeletonTracker``) on each pair; a restarted
  sequence resets it. It publishes the person's skeleton (``person_of``) whenever it
  changes (``PersonWatch``).
- ``skeleton_solver`` wraps a ``JointAngleSolver`` on that published person: the person
  model is the one owner of the bone lengths.

Here the three run in one thread: the hint of the previous pair is always there, so no image
ever waits (the gates' ``wait_s`` is 0). With ``message_precision`` (the default) each
stage's output is rounded as its message rounds it in the graph (float32 pixels and metres,
``sync.sent_*``), so the pipeline and an unsaturated graph compute the same numbers.
"""

from dataclasses import dataclass, field

import numpy as np

from stereo_mocap.core.body.joint_angles import JointAngleSolver, SkeletonPose
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.config import SkeletonTrackerConfig
from stereo_mocap.core.skeleton.tracker import SkeletonTracker
from stereo_mocap.core.sync import (
    SIDES,
    HintGate,
    HintGateConfig,
    PersonSkeleton,
    PersonWatch,
    StampPairer,
    seconds_to_ns,
    sent_hints,
    sent_observation,
    sent_points,
)
from stereo_mocap.core.tracking.lk_tracker import MarkerTracker, TrackerConfig
from stereo_mocap.core.tracking.observation import ViewObservation


@dataclass(frozen=True)
class PipelineConfig:
    """Configuration of the in-process pipeline (the same objects as the nodes' parameters).

    Attributes:
        tracker: both trackers' configuration.
        skeleton: the skeleton tracker's configuration.
        message_precision: hand each stage its input as the graph's messages carry it
            (float32 pixels and metres, NaN where LOST), so the pipeline computes what the
            node graph computes; False keeps float64 throughout.
    """

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    skeleton: SkeletonTrackerConfig = field(default_factory=SkeletonTrackerConfig)
    message_precision: bool = True


def person_of(tracker: SkeletonTracker, stamp_ns: int | None = None) -> PersonSkeleton:
    """The person model's skeleton now (what the triangulator publishes).

    Args:
        tracker: the skeleton tracker.
        stamp_ns: the last pair's stamp.
    """
    return PersonSkeleton(tracker.skeleton, int(tracker.person.version),
                          bool(tracker.person.calibrated), stamp_ns)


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
            the world frame (z up); None: derived from the person, as the triangulator does
            without ``world_from_left_*``.
        config: tunables.
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray] | None,
                 config: PipelineConfig | None = None):
        self.config = config or PipelineConfig()
        self.rig = rig
        self.trackers = (MarkerTracker(self.config.tracker), MarkerTracker(self.config.tracker))
        self.reconstructor = SkeletonTracker(rig, world_from_left, self.config.skeleton)
        # One thread: the previous pair's hints are always there, nothing waits.
        self.gates = (HintGate(HintGateConfig(wait_s=0.0)), HintGate(HintGateConfig(wait_s=0.0)))
        self.pairer = StampPairer(tolerance_ns=0, buffer_size=1)
        self._person_watch = PersonWatch()
        self.reset()

    def reset(self) -> None:
        """Start again: trackers, reconstruction and solver forget everything."""
        for tracker, gate in zip(self.trackers, self.gates, strict=True):
            tracker.reset()
            gate.reset()
        self.pairer.reset()
        self._reset_reconstruction()

    def _reset_reconstruction(self) -> None:
        self.reconstructor.reset()
        # The person model's prior; the first pair hands on its skeleton (the same one).
        self.solver = JointAngleSolver(self.reconstructor.skeleton)
        self._person_watch.reset()
        self._solver_restart = False

    @property
    def late_pairs(self) -> int:
        """Pairs dropped as late or duplicates (stamped at or before the last)."""
        return self.gates[0].order.dropped

    @property
    def person(self) -> PersonSkeleton:
        """The person's skeleton as the solver uses it (what the triangulator publishes)."""
        return person_of(self.reconstructor, self.pairer.last_pair_ns)

    def process(self, stamp_s: float, left_image: np.ndarray,
                right_image: np.ndarray) -> PipelineFrame | None:
        """Run one stereo pair through the pipeline.

        Args:
            stamp_s: capture stamp of the pair, seconds. A stamp more than ``reset_jump_s``
                (1 s) before the previous one starts a new sequence: everything is reset
                first, as in the graph; one less far back, or equal, is a late or duplicate
                pair: dropped, as in the graph (``sync.StampOrder``).
            left_image: (H, W) uint8 mono8 left image.
            right_image: (H, W) uint8 mono8 right image.

        Returns:
            The frame's observations, reconstruction and pose; None for a dropped pair
            (counted by ``late_pairs``).
        """
        stamp_s = float(stamp_s)
        stamp_ns = seconds_to_ns(stamp_s)
        if not all([gate.push(stamp_ns, image, 0.0)
                    for gate, image in zip(self.gates, (left_image, right_image), strict=True)]):
            return None
        observations = []
        for tracker, gate, image in zip(self.trackers, self.gates, (left_image, right_image),
                                        strict=True):
            (released,) = gate.release(0.0)
            if released.restart:
                tracker.reset()
            observation = tracker.update(image, released.hints, stamp_s)
            observations.append(sent_observation(observation) if self.config.message_precision
                                else observation)
        pair = None
        for side, observation in zip(SIDES, observations, strict=True):
            pair = self.pairer.add(side, stamp_ns, observation).pair or pair
        if pair.restarted:
            # As in the graph: the reconstruction starts again (and its person is handed on
            # anew); the solver keeps its skeleton and forgets its held angles.
            self.reconstructor.reset()
            self._person_watch.reset()
            self._solver_restart = True
        reconstruction = self.reconstructor.update(stamp_s, pair.left, pair.right)
        for gate, hints in zip(self.gates, (reconstruction.hints_left,
                                            reconstruction.hints_right), strict=True):
            if self.config.message_precision:
                hints = sent_hints(hints.stamped(stamp_s))
            gate.offer(stamp_ns, hints, stamp_s)
        # One owner of the person's geometry: the solver measures angles on the skeleton
        # the reconstruction holds (the triangulator publishes it when it changes).
        person = person_of(self.reconstructor, stamp_ns)
        if self._person_watch.changed(person):
            self.solver.skeleton = person.skeleton
        if self._solver_restart:
            self.solver.reset()
            self._solver_restart = False
        points = reconstruction.points_world
        if self.config.message_precision:
            points = sent_points(points, reconstruction.states)
        pose = self.solver.solve(points, reconstruction.states)
        return PipelineFrame(stamp_s, observations[0], observations[1], reconstruction, pose)
