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
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX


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


@dataclass(frozen=True)
class HypothesesConfig:
    """Tunables of the left/right decision.

    Attributes:
        sigma_m: expected error of a measured root bone, metres.
        decay: share of the accumulated evidence kept per frame (0-1).
        threshold: accumulated evidence (in sigmas) at which the swapped labels win.
    """

    sigma_m: float = 0.02
    decay: float = 0.8
    threshold: float = 8.0


class LimbSwapMonitor:
    """Accumulates the evidence for swapped arm and leg labels.

    Args:
        config: tunables.
    """

    def __init__(self, config: HypothesesConfig | None = None):
        self.config = config or HypothesesConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the evidence."""
        self.evidence = {name: 0.0 for name in PAIRS}

    def update(self, roots: np.ndarray, measured: np.ndarray,
               bone_lengths: np.ndarray) -> list[str]:
        """Add one frame's evidence; return the pairs whose labels should be swapped now.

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
            evidence = config.decay * self.evidence[name] + frame
            evidence = max(evidence, 0.0)   # evidence for the labels as they are is not kept
            if evidence >= config.threshold:
                out.append(name)
                evidence = 0.0
            self.evidence[name] = evidence
        return out


def swap_labels(assigned: np.ndarray, pair: str) -> None:
    """Exchange, in place, the (V, 16) blob labels of a pair's right and left chains."""
    right, left = list(PAIRS[pair].right), list(PAIRS[pair].left)
    assigned[:, right + left] = assigned[:, left + right]
