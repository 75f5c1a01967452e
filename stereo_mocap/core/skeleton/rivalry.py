"""Rival trackers: poses the search found, followed beside the tracker's own until one wins.

One frame does not tell a search's hypotheses apart (``search``): side-on, a body turned by
135 deg explains about as many markers as the unturned one, and wrong labels explain markers
too. So the best few are followed as whole trackers of their own (pose, motion, labels) for
``rival_frames`` frames beside the tracker's own pose; then the evidence decides.

Evidence is the marker-views each explained over those frames (``explained_markers``), less
``heading_cost`` per frame and radian of the rival's turn from the pose it was searched about:
a body turned by 180 deg with left and right exchanged explains the markers of a
straight-limbed person about as well as the true one, and people rarely turn that far unseen.
A rival replaces the tracker's own pose only when its evidence beats the own marker-views by
more than the rivalry's margin: none after a gap (nothing says the last pose is still right),
``min_gain`` per frame when the search ran while tracking (the own pose was tracked until a
few frames ago; a near tie is no reason to jump).
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.search import SearchConfig


@dataclass
class Rival:
    """One followed hypothesis.

    Attributes:
        tracker: its own skeleton tracker (a copy of the owner's, posed on the hypothesis).
        yaw_rad: its heading change from the pose the search was about, radians.
        result: its result for the latest frame.
        score: marker-views its fits explained so far.
    """

    tracker: object
    yaw_rad: float
    result: ReconstructionResult
    score: int = 0


class Rivalry:
    """The rivals of one search, and the evidence gathered so far.

    Args:
        rivals: the hypotheses followed, each already tracked on the search's frame.
        config: the search's tunables (``rival_frames``, ``heading_cost``).
        margin_per_frame: marker-views per frame a rival must win by.
    """

    def __init__(self, rivals: list[Rival], config: SearchConfig, margin_per_frame: float):
        self.rivals = rivals
        self._config = config
        self._margin = margin_per_frame * config.rival_frames
        self._frames_left = config.rival_frames
        self.own_score = 0

    def follow(self, stamp_s: float, left, right) -> None:
        """Track one more frame with every rival (not on the frame the rivalry started)."""
        for rival in self.rivals:
            rival.result = rival.tracker.update(stamp_s, left, right)

    def count(self, own_explained: int) -> None:
        """Add a frame's evidence: the own fit's explained marker-views and the rivals'."""
        self.own_score += own_explained
        for rival in self.rivals:
            rival.score += rival.tracker.explained
        self._frames_left -= 1

    @property
    def decided(self) -> bool:
        """Whether the rivals have been followed for ``rival_frames`` frames."""
        return self._frames_left <= 0

    def evidence(self, rival: Rival) -> float:
        """A rival's score less the cost of its turn."""
        turn = abs(np.angle(np.exp(1j * rival.yaw_rad)))
        return rival.score - self._config.heading_cost * self._config.rival_frames * turn

    def winner(self) -> Rival | None:
        """The rival whose evidence beats the own pose's by more than the margin, if any."""
        if not self.rivals:
            return None
        best = max(self.rivals, key=self.evidence)
        return best if self.evidence(best) > self.own_score + self._margin else None

    def verdict(self, rival: Rival) -> str:
        """A warning saying why ``rival`` replaced the own pose."""
        return (f'a pose found by the search, turned {np.degrees(rival.yaw_rad):.0f} deg, '
                f'explained {rival.score} marker-views over {self._config.rival_frames} '
                f'frames against {self.own_score} going on from the tracked pose: '
                f'switched to it')
