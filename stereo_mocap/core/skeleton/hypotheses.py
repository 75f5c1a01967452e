"""Left/right hypotheses for the arms and the legs, decided over several frames.

A pair of limbs labelled the wrong way round (both knees and ankles given to the other leg, as
happens when the legs pass each other in the image during a jump) is consistent with itself:
every bone of each limb has its length, the fit follows, and gating keeps the wrong labels.
What gives it away is the bone from each limb to its root: a knee on the other leg sits
``sqrt(L^2 + d^2) - L`` too far from its hip (about 4 cm for a 0.4 m thigh and hips 0.18 m
apart; 12 cm for an elbow and shoulders 0.3 m apart). One frame of that is noise; many are not.

The same holds one joint further out: the ankles alone can cross while the knees stay right
(feet together after a jump, then apart again: measured on CMU 01_01, where both shanks came
out 4-6 cm too long for the rest of the clip while the crossed lengths matched). So the wrists
and the ankles are pairs of their own, rooted at the elbows and the knees.

So every frame each hypothesis (identity, swapped) of each pair is scored by the root-bone
errors of its first joints measured in both views, and the difference, in units of
``sigma_m``, is accumulated with a decay. When the swapped hypothesis leads by ``threshold``,
the pair's labels are exchanged and the evidence starts again.

A limb can also be labelled folded: its middle joint on the end's marker and the end on the
middle's (an elbow on its wrist's marker and the wrist on the elbow's, 19-20 cm off each,
for up to 40 frames on CMU 131_01 and 01_01 before this check). That passes every image
test: the second bone keeps its length, and at 4-5 m on a 0.3 m baseline the fit hardly
feels the first, whose error lies mostly in depth (10 cm of depth is under a pixel in each
view). Three views of the same bone in 3D do tell: triangulated markers of correctly
labelled joints gave bone lengths within 8 mm (p99; 40 mm at most, 20 000 joint pairs of the
five realistic scenes), while a fold puts the end's marker 1-10 cm off the upper segment's
length from the root. So for each limb whose root, middle and end are all measured in both
views the folded hypothesis is scored the same way, in units of ``fold_sigma_m``, and only
while it is itself consistent (its root bone within ``fold_gate_m``): a limb whose labels are
wrong in some other way is no evidence for a fold. A fold decides on less evidence than a
left/right exchange (``fold_threshold``, 2.5 units against 8): it begins where the elbow and
wrist overlap in the image (both views' LK trackers slide from one marker onto the other), so
its evidence comes in the few frames before the arm bends to where both labellings fit
(wrist as far from the shoulder as the upper arm is long), and each frame of it costs two
joints 19 cm. On CMU 01_01 and the run, waiting for 8 units left folds of 4-11 frames; from
1.5 to 3 units the five realistic scenes give the same or better figures, and at 1 a false
fold on 131_01 loses the body.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tunables import tunable


@dataclass(frozen=True)
class LimbPair:
    """A right and a left chain whose labels may be exchanged.

    Attributes:
        roots: (right, left) joints the chains hang from (their labels are not exchanged).
        right, left: the chains' joints from the root outwards; the first is scored.
    """

    roots: tuple[int, int]
    right: tuple[int, ...]
    left: tuple[int, ...]

    @property
    def joints(self) -> tuple[int, ...]:
        """Every joint whose label an exchange moves."""
        return self.right + self.left


def _pair(root: str, *chain: str) -> LimbPair:
    j = JOINT_INDEX
    return LimbPair((j['r_' + root], j['l_' + root]), tuple(j['r_' + n] for n in chain),
                    tuple(j['l_' + n] for n in chain))


# Whole limbs first: when a whole limb is crossed its end's evidence is the limb's.
PAIRS: dict[str, LimbPair] = {
    'arms': _pair('shoulder', 'elbow', 'wrist'),
    'legs': _pair('hip', 'knee', 'ankle'),
    'wrists': _pair('elbow', 'wrist'),
    'ankles': _pair('knee', 'ankle'),
}

# Limbs whose middle and end labels may be exchanged: (root, middle, end) joints.
FOLDS: dict[str, tuple[int, int, int]] = {
    f'{side} {limb}': tuple(JOINT_INDEX[f'{side[0]}_{name}'] for name in joints)
    for side in ('right', 'left')
    for limb, joints in (('arm', ('shoulder', 'elbow', 'wrist')),
                         ('leg', ('hip', 'knee', 'ankle')))
}


@dataclass(frozen=True)
class HypothesesConfig:
    """Tunables of the left/right and folded-limb decisions.

    Attributes:
        sigma_m: expected error of a measured root bone, metres.
        decay: share of the accumulated evidence kept per frame (0-1).
        threshold: accumulated evidence (in sigmas) at which the swapped labels win.
        fold_sigma_m: the same unit for a folded limb's evidence, metres (its bones are
            all triangulated: measured in both views, not predicted).
        fold_gate_m: a folded hypothesis whose root bone is off by more than this is not
            evidence for the fold, metres.
        fold_threshold: accumulated evidence (in ``fold_sigma_m``) at which the folded
            labels win.
    """

    sigma_m: float = tunable(0.02, 'expected error of a measured root bone', 'm')
    decay: float = tunable(0.8, 'share of the accumulated evidence kept per frame (0-1)')
    threshold: float = tunable(
        8.0, 'accumulated evidence (in sigmas) at which the swapped labels win')
    fold_sigma_m: float = tunable(
        0.012, "the same unit for a folded limb's evidence (its bones are all triangulated: "
        'measured in both views, not predicted)', 'm')
    fold_gate_m: float = tunable(
        0.02, 'a folded hypothesis whose root bone is off by more than this is not evidence '
        'for the fold', 'm')
    fold_threshold: float = tunable(
        2.5, 'accumulated evidence (in fold_sigma_m) at which the folded labels win')

    def __post_init__(self):
        if not (self.sigma_m > 0 and self.fold_sigma_m > 0 and self.fold_gate_m > 0
                and 0 <= self.decay <= 1 and self.threshold > 0 and self.fold_threshold > 0):
            raise StereoMocapError('skeleton.hypotheses: sigma_m, fold_sigma_m, fold_gate_m, '
                                   'threshold and fold_threshold must be positive, decay in '
                                   '[0, 1]')


class LimbSwapMonitor:
    """Accumulates the evidence for swapped (left/right) and folded arm and leg labels.

    Args:
        config: tunables.
    """

    def __init__(self, config: HypothesesConfig | None = None):
        self.config = config or HypothesesConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the evidence."""
        self.evidence = {name: 0.0 for name in (*PAIRS, *FOLDS)}

    def update(self, roots: np.ndarray, measured: np.ndarray,
               bone_lengths: np.ndarray) -> list[str]:
        """Add one frame's evidence; return the pairs and folds to exchange now.

        Args:
            roots: (16, 3) where each limb root is, metres, world (fitted or measured).
            measured: (16, 3) joints triangulated from both views, NaN where not.
            bone_lengths: (16,) the person's segment lengths, metres.
        """
        config = self.config
        out = []
        for name, pair in PAIRS.items():
            frame = 0.0
            (rr, lr), rm, lm = pair.roots, pair.right[0], pair.left[0]
            for middle, own, other in ((rm, rr, lr), (lm, lr, rr)):
                if not np.all(np.isfinite(measured[middle])):
                    continue
                length = bone_lengths[middle]
                own_error = abs(np.linalg.norm(measured[middle] - roots[own]) - length)
                other_error = abs(np.linalg.norm(measured[middle] - roots[other]) - length)
                frame += (own_error - other_error) / config.sigma_m
            self._accumulate(name, frame, config.threshold, out)
        for name, (root, middle, end) in FOLDS.items():
            if not np.all(np.isfinite(measured[[root, middle, end]])):
                continue
            length = bone_lengths[middle]
            own_error = abs(np.linalg.norm(measured[middle] - measured[root]) - length)
            folded_error = abs(np.linalg.norm(measured[end] - measured[root]) - length)
            frame = (own_error - folded_error) / config.fold_sigma_m
            self._accumulate(name, frame if folded_error <= config.fold_gate_m
                             else min(frame, 0.0), config.fold_threshold, out)
        return out

    def _accumulate(self, name: str, frame: float, threshold: float, out: list[str]) -> None:
        """Add a frame's evidence for exchanging ``name``; append it to ``out`` if it wins."""
        evidence = self.config.decay * self.evidence[name] + frame
        evidence = max(evidence, 0.0)   # evidence for the labels as they are is not kept
        if evidence >= threshold:
            out.append(name)
            evidence = 0.0
        self.evidence[name] = evidence


def exchanged_joints(name: str) -> list[int]:
    """The joints whose labels exchanging a pair's chains or a limb's fold moves."""
    return list(FOLDS[name][1:]) if name in FOLDS else list(PAIRS[name].joints)


def swap_labels(assigned: np.ndarray, name: str) -> None:
    """Exchange, in place, the (V, 16) blob labels of a pair's chains or a folded limb's."""
    if name in FOLDS:
        _, middle, end = FOLDS[name]
        assigned[:, [middle, end]] = assigned[:, [end, middle]]
        return
    right, left = list(PAIRS[name].right), list(PAIRS[name].left)
    assigned[:, right + left] = assigned[:, left + right]
