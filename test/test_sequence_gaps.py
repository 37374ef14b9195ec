"""Loss counting from publication sequence numbers (cmm_ros.nodes.sequence), pure."""

from __future__ import annotations

from cmm_ros.nodes.sequence import SequenceGaps, sequence_number


def _info(seq):
    return {'publication_sequence_number': seq}


def test_one_publisher_gaps_counted_exactly() -> None:
    g = SequenceGaps()
    sent = [s for s in range(1, 5001) if not (1000 < s <= 3031 or s in (4000, 4002))]
    for s in sent:
        g.update(_info(s))
    assert g.lost == 2031 + 2 and g.gaps == 3 and g.largest == 2031
    assert g.received == len(sent)


def test_messages_without_info_fill_their_places() -> None:
    g = SequenceGaps()
    g.update(_info(1))
    for _ in range(9):               # 2..10 taken without info
        g.update(None)
    g.update(_info(11))
    assert g.lost == 0
    for _ in range(3):               # 12..14 without info, 15..19 lost
        g.update(None)
    g.update(_info(20))
    assert g.lost == 5 and g.unsupported == 12


def test_first_number_and_restarted_publisher_are_no_loss() -> None:
    g = SequenceGaps()
    g.update(_info(57))              # sent before matching: not for us
    g.update(_info(58))
    g.update(_info(1))               # the publisher restarted
    g.update(_info(2))
    assert g.lost == 0
    # ...but the stream did not begin at its first message, and that is said
    assert g.before_first == 56 and g.summary()['before_first'] == 56


def test_a_publisher_joining_late_reports_what_it_sent_before() -> None:
    gids = {b'a'}
    g = SequenceGaps(lambda: gids)
    for s in range(1, 11):
        g.update(_info(s))
    assert g.before_first == 0
    gids = {b'a', b'b'}
    g.update(_info(84))              # b (a restarted node) matched at its 84th message
    g.update(_info(11))
    g.update(_info(85))
    assert g.lost == 0 and g.before_first == 83 and g.streams == 2


def test_two_publishers_told_apart_by_continuity_and_gids() -> None:
    gids = {b'a'}
    g = SequenceGaps(lambda: gids)
    for s in range(1, 101):
        g.update(_info(s))
    gids = {b'a', b'b'}
    g.update(_info(40))              # b joins with a number below a's: new stream
    for s in range(101, 200):
        g.update(_info(s))
        g.update(_info(s - 60))
    g.update(_info(205))             # a lost 200..204
    assert g.lost == 5 and g.streams == 2


def test_unsupported_numbers() -> None:
    assert sequence_number({'publication_sequence_number': 2 ** 64 - 1}) is None
    assert sequence_number({'publication_sequence_number': 0}) is None
    assert sequence_number(None) is None
    assert sequence_number(_info(3)) == 3


def test_four_publishers_with_close_numbers_no_false_loss() -> None:
    """/diagnostics: every node publishes about once a second, numbers close together;
    all four are in the graph before the first message arrives."""
    gids = {b'a', b'b', b'c', b'd'}
    g = SequenceGaps(lambda: gids)
    starts = {b'a': 140, b'b': 146, b'c': 146, b'd': 3}
    for i in range(300):
        for s0 in starts.values():
            g.update(_info(s0 + i))
    assert g.lost == 0 and g.streams == 4
    g.update(_info(146 + 300 + 7))       # b or c lost 7
    assert g.lost == 7
