"""ros.delivery: what publication sequence numbers say a subscriber missed."""

from stereo_mocap.ros.delivery import DeliveryLedger, TopicDelivery


def _delivered(numbers, publishers: int = 1) -> TopicDelivery:
    delivery = TopicDelivery(publishers=publishers)
    for number in numbers:
        delivery.add(number)
    return delivery


def test_every_message_from_the_first_is_no_shortfall():
    delivery = _delivered(range(1, 301))
    assert delivery.received == 300 and delivery.shortfall() is None
    assert delivery.summary() == '(sequence 1-300)'


def test_a_late_subscription_and_gaps_are_named_with_their_numbers():
    delivery = _delivered([5, 6, 7, 9, 10, 14])
    assert delivery.before_subscription == 4 and delivery.gaps == 4
    assert delivery.shortfall() == ('4 published before the subscription was matched '
                                    '(sequence 1-4); 4 lost between sequence 5 and 14')


def test_numbers_that_cannot_be_trusted_are_not_checked():
    # Two publishers interleave their numbers; a restarted one counts from 1 again; a
    # middleware without numbers gives 0.
    assert _delivered([1, 1, 2, 2], publishers=2).shortfall() is None
    assert _delivered([1, 1, 2, 2], publishers=2).summary() == (
        '(sequence numbers not checked: 2 publishers)')
    restarted = _delivered([7, 8, 1, 2])
    assert restarted.shortfall() is None and restarted.repeated == 2
    assert _delivered([0, 0, None]).summary() == (
        '(sequence numbers not checked: no sequence numbers)')
    assert TopicDelivery().summary() == '' and TopicDelivery().shortfall() is None


def test_the_ledger_keeps_one_account_per_topic():
    ledger = DeliveryLedger()
    ledger.saw_publishers('/b', 1)
    for number in (3, 4):
        ledger.add('/a', number)
    ledger.add('/b', 1)
    ledger.saw_publishers('/c', 2)
    ledger.add('/c', 9)
    assert ledger.shortfalls() == {
        '/a': '2 published before the subscription was matched (sequence 1-2)'}
