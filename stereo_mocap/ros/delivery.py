"""What a topic's publication sequence numbers say about the messages a subscriber missed.

Every DDS writer numbers its samples 1, 2, 3, ... and the number comes with each message
(rmw's ``publication_sequence_number``, in rclpy's message info). For a topic with one
publisher, a subscriber that received numbers ``first..last`` knows, without being told by
anyone:

- ``first - 1`` messages were published before it was matched (volatile durability: it
  never sees them), as when a subscription is created, or matched, after the publisher
  started;
- ``last - first + 1 - received`` messages in between never arrived (gaps);
- messages after ``last``, and all of them when none arrived, are invisible to it: only
  the publisher's own count (e.g. the source's "N stereo pairs published" log line) shows
  those.

With several publishers on a topic the numbers interleave and say nothing; the ledger then
only counts. A number of 0 or none means the middleware does not report them.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class TopicDelivery:
    """The messages one topic delivered, by publication sequence number.

    Attributes:
        received: messages received.
        first, last: the lowest and highest sequence number received (None before one).
        gaps: numbers skipped between consecutive messages (missing in between).
        repeated: messages whose number was not above the last (a second publisher, or a
            publisher restarted and counting from 1 again).
        unnumbered: messages that came without a sequence number.
        publishers: the most publishers the topic was seen with.
    """

    received: int = 0
    first: int | None = None
    last: int | None = None
    gaps: int = 0
    repeated: int = 0
    unnumbered: int = 0
    publishers: int = 1

    def add(self, sequence_number: int | None) -> None:
        """Count one received message with its publication sequence number."""
        self.received += 1
        if not sequence_number or sequence_number < 0:
            self.unnumbered += 1
            return
        if self.last is None:
            self.first = self.last = sequence_number
        elif sequence_number > self.last:
            self.gaps += sequence_number - self.last - 1
            self.last = sequence_number
        else:
            self.repeated += 1

    @property
    def checkable(self) -> bool:
        """True when the numbers say what was missed: one publisher, every message numbered."""
        return (self.publishers <= 1 and not self.repeated and not self.unnumbered
                and self.first is not None)

    @property
    def before_subscription(self) -> int:
        """Messages published before this subscriber received its first one."""
        return self.first - 1 if self.checkable else 0

    def shortfall(self) -> str | None:
        """The messages this topic is known to have missed, as a phrase; None when none."""
        if not self.checkable:
            return None
        causes = []
        if self.before_subscription:
            causes.append(f'{self.before_subscription} published before the subscription '
                          f'was matched (sequence 1-{self.first - 1})')
        if self.gaps:
            causes.append(f'{self.gaps} lost between sequence {self.first} and {self.last}')
        return '; '.join(causes) or None

    def summary(self) -> str:
        """e.g. ``(sequence 1-300)``, or why the numbers were not checked ('' for none)."""
        if self.received == 0:
            return ''
        if self.checkable:
            return f'(sequence {self.first}-{self.last})'
        if self.publishers > 1:
            why = f'{self.publishers} publishers'
        elif self.unnumbered:
            why = 'no sequence numbers'
        else:
            why = f'{self.repeated} repeated'
        return f'(sequence numbers not checked: {why})'


@dataclass
class DeliveryLedger:
    """Per topic, what was received (:class:`TopicDelivery`)."""

    topics: dict[str, TopicDelivery] = field(default_factory=dict)

    def add(self, topic: str, sequence_number: int | None) -> None:
        """Count one message of ``topic``."""
        self.topics.setdefault(topic, TopicDelivery()).add(sequence_number)

    def saw_publishers(self, topic: str, count: int) -> None:
        """Note that ``topic`` had ``count`` publishers at some moment."""
        delivery = self.topics.setdefault(topic, TopicDelivery())
        delivery.publishers = max(delivery.publishers, count)

    def shortfalls(self) -> dict[str, str]:
        """Topic -> what it missed, for every topic that is known to have missed something."""
        return {topic: text for topic, delivery in self.topics.items()
                if (text := delivery.shortfall())}
