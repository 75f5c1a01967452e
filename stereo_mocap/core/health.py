"""Per-cause counters and the health a node reports from them (``/diagnostics``).

The core objects count what they decide (``StampOrder``: late, duplicate, reset;
``StampPairer``: unpaired, skipped, one-view pairs, silent cameras; ``HintGate``: waits,
timeouts; ``MarkerTracker``: stale hints). What is counted by cause where it is found
(a bad image by what is wrong with it) goes in a ``CauseCounts``. ``HealthWatch`` turns a
node's counters into a level and a message, about once a second: a counter of a problem
that grew since the last report makes it WARN or ERROR, as does a condition the node states
(a camera silent, no calibration yet). Nothing here knows ROS: the node publishes the
result as a ``diagnostic_msgs/DiagnosticStatus``.
"""

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

OK, WARN, ERROR = 0, 1, 2
LEVEL_NAMES = ('OK', 'WARN', 'ERROR')


class CauseCounts:
    """Events counted by cause, e.g. bad images by 'size', 'encoding', 'truncated'.

    Args:
        prefix: put before each cause in ``counters()`` ('bad_image.').
    """

    def __init__(self, prefix: str = ''):
        self.prefix = prefix
        self.counts: dict[str, int] = {}

    def add(self, cause: str, count: int = 1) -> bool:
        """Count ``count`` events of ``cause``; True when it is the cause's first."""
        first = cause not in self.counts
        self.counts[cause] = self.counts.get(cause, 0) + int(count)
        return first

    @property
    def total(self) -> int:
        """Events of every cause."""
        return sum(self.counts.values())

    def counters(self) -> dict[str, int]:
        """``prefix + cause`` -> count, causes in the order first seen."""
        return {self.prefix + cause: count for cause, count in self.counts.items()}


@dataclass(frozen=True)
class Health:
    """A node's state at one report.

    Attributes:
        level: ``OK``, ``WARN`` or ``ERROR`` (0, 1, 2, as ``diagnostic_msgs`` has them).
        message: 'ok', or what is wrong now, most severe first ('; '-separated).
        counters: every counter by name (totals since start-up).
    """

    level: int
    message: str
    counters: dict[str, int | float] = field(default_factory=dict)

    @property
    def level_name(self) -> str:
        """'OK', 'WARN' or 'ERROR'."""
        return LEVEL_NAMES[self.level]

    def summary(self) -> str:
        """One line of every counter, e.g. 'images 300, bad_image.size 2, late 0'."""
        return ', '.join(f'{name} {_number(value)}' for name, value in self.counters.items())


class HealthWatch:
    """A node's health from its counters: which ones are problems, and how bad.

    Args:
        warn_on: counter names (or prefixes ending in '.') whose growth since the last
            report makes the node WARN.
        error_on: the same for ERROR.
    """

    def __init__(self, warn_on: Iterable[str] = (), error_on: Iterable[str] = ()):
        self.warn_on, self.error_on = tuple(warn_on), tuple(error_on)
        self._last: dict[str, int | float] = {}

    def report(self, counters: Mapping[str, int | float],
               conditions: Iterable[tuple[int, str]] = ()) -> Health:
        """The health now; the growth of the counters is measured from the last report.

        Args:
            counters: every counter by name (totals).
            conditions: (level, text) the node states now, e.g. (ERROR, 'both cameras
                silent').
        """
        problems = [(level, text) for level, text in conditions if level > OK]
        for name, value in counters.items():
            grown = value - self._last.get(name, 0)
            level = self._level_of(name)
            if grown > 0 and level > OK:
                problems.append((level, f'{_number(grown)} {name} since the last report'))
        self._last = dict(counters)
        problems.sort(key=lambda problem: -problem[0])
        level = problems[0][0] if problems else OK
        message = '; '.join(text for _, text in problems) if problems else 'ok'
        return Health(level, message, dict(counters))

    def _level_of(self, name: str) -> int:
        if any(_matches(name, pattern) for pattern in self.error_on):
            return ERROR
        if any(_matches(name, pattern) for pattern in self.warn_on):
            return WARN
        return OK


def _matches(name: str, pattern: str) -> bool:
    return name.startswith(pattern) if pattern.endswith('.') else name == pattern


def _number(value: int | float) -> str:
    return f'{value:g}' if isinstance(value, float) else str(value)
