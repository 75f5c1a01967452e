"""The whole method in one process: two trackers -> reconstruction -> joint-angle solver.

These are the same core objects the ROS nodes call, with the same per-frame logic between
them, so offline processing, the benchmarks and the live graph cannot drift apart:

- ``lk_tracker`` wraps a ``MarkerTracker`` behind a ``sync.HintGate``: each image is tracked
  with the hints computed from the pair before it (hints of pair t go with pair t + 1), which
  the tracker carries to the image's stamp; a late or duplicate image is dropped, a stamp
  jumping back more than `reset_jump_s` resets the tracker (``sync.StampOrder``).
- ``triangulator`` pairs the trackers' observations with a ``sync.StampPairer`` and runs the
  reconstruction built by ``make_reconstructor`` (``model``: the skeleton tracker, or the
  per-joint points reconstruction); a restarted sequence resets it. It publishes the
  person's skeleton (``person_of``) whenever it changes (``PersonWatch``).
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
from stereo_mocap.core.body.skeleton import Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.reconstruction import ReconstructionConfig, StereoReconstructor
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

#: The reconstruction models: the skeleton tracker (``core.skeleton``) and the per-joint
#: points reconstruction (``core.reconstruction``, kept for comparison).
MODELS = ('skeleton', 'points')


@dataclass(frozen=True)
class PipelineConfig:
    """Configuration of the in-process pipeline (the same objects as the nodes' parameters).

    Attributes:
        tracker: both trackers' configuration.
        model: 'skeleton' (the skeleton tracker) or 'points' (per-joint reconstruction).
        skeleton: the skeleton tracker's configuration.
        reconstruction: the per-joint reconstruction's configuration.
        message_precision: hand each stage its input as the graph's messages carry it
            (float32 pixels and metres, NaN where LOST), so the pipeline computes what the
            node graph computes; False keeps float64 throughout.
    """

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    model: str = 'skeleton'
    skeleton: SkeletonTrackerConfig = field(default_factory=SkeletonTrackerConfig)
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)
    message_precision: bool = True

    def __post_init__(self):
        check_model(self.model)


def check_model(model) -> str:
    """``model`` if it is one of ``MODELS``; else a StereoMocapError naming the choices."""
    if model not in MODELS:
        raise StereoMocapError(f'model must be one of {", ".join(MODELS)}, got {model!r}')
    return model


Reconstructor = SkeletonTracker | StereoReconstructor


def check_world(world_from_left, model: str) -> None:
    """A StereoMocapError when the model needs a world pose and none is given."""
    if world_from_left is None and model != 'skeleton':
        raise StereoMocapError(
            f'model {model} needs the world pose of the cameras (world_from_left_rotation and '
            f'world_from_left_translation, e.g. the params file calibrate --world writes); '
            f'only model skeleton derives it from the person')


def make_reconstructor(rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray] | None,
                       model: str, skeleton: SkeletonTrackerConfig | None = None,
                       reconstruction: ReconstructionConfig | None = None) -> Reconstructor:
    """The per-frame stereo core object of a model (the pipeline's and the triangulator's).

    Args:
        rig: the calibrated stereo pair.
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world frame (z up); None: the skeleton tracker derives it from the person
            (``core.skeleton.world``).
        model: one of ``MODELS``.
        skeleton: the skeleton tracker's configuration (model 'skeleton').
        reconstruction: the points reconstruction's configuration (model 'points').

    Raises:
        StereoMocapError: an unknown model, or no world pose for the points model.
    """
    check_world(world_from_left, model)
    if check_model(model) == 'skeleton':
        return SkeletonTracker(rig, world_from_left, skeleton or SkeletonTrackerConfig())
    return StereoReconstructor(rig, world_from_left, reconstruction or ReconstructionConfig())


def person_of(reconstructor: Reconstructor, default: Skeleton,
              stamp_ns: int | None = None) -> PersonSkeleton:
    """The person model's skeleton now.

    Args:
        reconstructor: the reconstruction (``make_reconstructor``).
        default: for the points model, the skeleton until its bone lengths are measured
            (then those lengths along the default's rest directions).
        stamp_ns: the last pair's stamp.
    """
    if isinstance(reconstructor, SkeletonTracker):
        person = reconstructor.person
        return PersonSkeleton(reconstructor.skeleton, int(person.version),
                              bool(person.calibrated), 'skeleton', stamp_ns)
    if reconstructor.bone_lengths_ready:
        return PersonSkeleton(reconstructor.person_skeleton(default), 1, True, 'points',
                              stamp_ns)
    return PersonSkeleton(default, 0, False, 'points', stamp_ns)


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
            the world frame (z up); None: derived from the person (skeleton model only), as
            the triangulator does without ``world_from_left_*``.
        config: tunables.
        skeleton: the solver's skeleton before this person's bone lengths are measured
            (points model; default: proportions for the reconstruction's ``body_height_m``).
            The skeleton model hands the solver its person model's skeleton from the first
            pair on.
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray] | None,
                 config: PipelineConfig | None = None, skeleton: Skeleton | None = None):
        self.config = config or PipelineConfig()
        self.rig = rig
        self.trackers = (MarkerTracker(self.config.tracker), MarkerTracker(self.config.tracker))
        self.reconstructor = make_reconstructor(rig, world_from_left, self.config.model,
                                                self.config.skeleton,
                                                self.config.reconstruction)
        self._default_skeleton = skeleton or Skeleton.from_height(
            self.config.reconstruction.body_height_m)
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
        self.solver = JointAngleSolver(self._default_skeleton)
        self._person_watch.reset()
        self._solver_restart = False

    @property
    def late_pairs(self) -> int:
        """Pairs dropped as late or duplicates (stamped at or before the last)."""
        return self.gates[0].order.dropped

    @property
    def person(self) -> PersonSkeleton:
        """The person's skeleton as the solver uses it (what the triangulator publishes)."""
        return person_of(self.reconstructor, self._default_skeleton, self.pairer.last_pair_ns)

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
        person = person_of(self.reconstructor, self._default_skeleton, stamp_ns)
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
