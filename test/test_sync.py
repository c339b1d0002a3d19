"""Stamp synchroniser: exact and slop pairing, bounded queues, latched target, every drop counted with its reason."""

import pytest

from dpcr_ros.ros.sync import (DROP_NO_LATCHED, DROP_NO_PARTNER, DROP_OVERFLOW, DROP_TIME_JUMP,
                               StampSynchronizer)

MS = 1_000_000
STREAMS = ("source", "target", "hypotheses")


def _offer(sync, stream, stamp, item=None):
    return sync.add(stream, stamp, item if item is not None else f"{stream}@{stamp}")


def test_exact_stamps_pair_in_any_arrival_order():
    sync = StampSynchronizer(STREAMS)
    assert _offer(sync, "hypotheses", 100) == ([], [])
    assert _offer(sync, "target", 100) == ([], [])
    matches, drops = _offer(sync, "source", 100)
    assert drops == [] and len(matches) == 1
    match = matches[0]
    assert match.stamp_ns == 100 and match.skew_ns == 0
    assert match.items == {"source": "source@100", "target": "target@100", "hypotheses": "hypotheses@100"}
    assert sync.pending() == {"source": 0, "target": 0, "hypotheses": 0}


def test_exact_mode_does_not_pair_stamps_one_nanosecond_apart():
    sync = StampSynchronizer(STREAMS)
    _offer(sync, "source", 100)
    _offer(sync, "target", 101)
    matches, _ = _offer(sync, "hypotheses", 100)
    assert matches == []


def test_slop_pairs_nearest_stamps_and_reports_skew():
    sync = StampSynchronizer(STREAMS, slop_ns=10 * MS)
    _offer(sync, "source", 100 * MS)
    _offer(sync, "target", 96 * MS)
    _offer(sync, "target", 103 * MS)  # nearer to the source than 96 ms
    matches, drops = _offer(sync, "hypotheses", 108 * MS)
    assert len(matches) == 1
    assert matches[0].stamps_ns == {"source": 100 * MS, "target": 103 * MS, "hypotheses": 108 * MS}
    assert matches[0].skew_ns == 8 * MS
    assert drops == [] and sync.pending()["target"] == 1  # target@96 ms could still pair a source up to 106 ms
    _, drops = _offer(sync, "source", 107 * MS)
    assert [(d.stream, d.stamp_ns, d.reason) for d in drops] == [("target", 96 * MS, DROP_NO_PARTNER)]


def test_stamps_outside_the_slop_never_pair_and_are_dropped_as_unpairable():
    sync = StampSynchronizer(STREAMS, slop_ns=5 * MS)
    _offer(sync, "source", 100 * MS)
    _offer(sync, "hypotheses", 100 * MS)
    matches, drops = _offer(sync, "target", 120 * MS)  # target has moved past source + slop
    assert matches == []
    assert [(d.stream, d.stamp_ns, d.reason) for d in drops] == [("source", 100 * MS, DROP_NO_PARTNER)]
    # hypotheses@100 ms goes as soon as the source stream moves past it as well.
    matches, drops = _offer(sync, "source", 120 * MS)
    assert [(d.stream, d.stamp_ns, d.reason) for d in drops] == [("hypotheses", 100 * MS, DROP_NO_PARTNER)]
    assert sync.drops[DROP_NO_PARTNER] == 2 and sync.drops_by_stream["source"] == 1


def test_a_pivot_whose_partner_was_skipped_is_dropped_but_the_next_one_pairs():
    sync = StampSynchronizer(STREAMS)
    for stamp in (1, 2, 3):
        _offer(sync, "source", stamp)
        _offer(sync, "target", stamp)
        if stamp != 2:  # hypotheses for stamp 2 never come
            _offer(sync, "hypotheses", stamp)
    assert sync.matches == 2
    assert sync.drops[DROP_NO_PARTNER] == 2  # source@2 and target@2
    assert sync.pending() == {"source": 0, "target": 0, "hypotheses": 0}


def test_queues_are_bounded_and_overflow_is_counted():
    sync = StampSynchronizer(STREAMS, queue_size=3)
    all_drops = []
    for stamp in range(1, 6):
        all_drops += _offer(sync, "source", stamp)[1]
    assert sync.pending()["source"] == 3
    assert [(d.stamp_ns, d.reason) for d in all_drops] == [(1, DROP_OVERFLOW), (2, DROP_OVERFLOW)]
    # The three newest are still pairable.
    _offer(sync, "target", 4)
    matches, _ = _offer(sync, "hypotheses", 4)
    assert [m.stamp_ns for m in matches] == [4]


def test_latched_target_is_reused_for_every_source():
    sync = StampSynchronizer(STREAMS, latched="target")
    _offer(sync, "target", 5, item="map")
    stamps = []
    for stamp in (100, 200, 300):
        _offer(sync, "source", stamp)
        matches, _ = _offer(sync, "hypotheses", stamp)
        stamps += [m.stamp_ns for m in matches]
        assert matches[0].items["target"] == "map" and matches[0].stamps_ns["target"] == 5
        assert matches[0].skew_ns == 0  # the latched stamp does not count as skew
    assert stamps == [100, 200, 300]
    _offer(sync, "target", 250, item="new map")
    _offer(sync, "source", 400)
    matches, _ = _offer(sync, "hypotheses", 400)
    assert matches[0].items["target"] == "new map"


def test_sources_wait_for_the_first_latched_target_and_overflow_names_it():
    sync = StampSynchronizer(("source", "target"), latched="target", queue_size=2)
    drops = []
    for stamp in (1, 2, 3):
        drops += _offer(sync, "source", stamp)[1]
    assert [d.reason for d in drops] == [DROP_NO_LATCHED]
    matches, _ = _offer(sync, "target", 0, item="map")
    assert [m.stamp_ns for m in matches] == [2, 3]


def test_two_stream_mode_pairs_source_and_target_only():
    sync = StampSynchronizer(("source", "target"), slop_ns=2)
    _offer(sync, "target", 10)
    matches, _ = _offer(sync, "source", 11)
    assert len(matches) == 1 and matches[0].skew_ns == 1


def test_stamp_going_backwards_clears_the_queues():
    sync = StampSynchronizer(STREAMS)
    _offer(sync, "source", 1000)
    _offer(sync, "target", 1000)
    matches, drops = _offer(sync, "source", 10)  # bag restarted
    assert matches == []
    assert sorted((d.stream, d.reason) for d in drops) == [("source", DROP_TIME_JUMP), ("target", DROP_TIME_JUMP)]
    _offer(sync, "target", 10)
    matches, _ = _offer(sync, "hypotheses", 10)
    assert [m.stamp_ns for m in matches] == [10]


@pytest.mark.parametrize("kwargs", [dict(slop_ns=-1), dict(queue_size=0), dict(latched="source"),
                                    dict(latched="clock")])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        StampSynchronizer(STREAMS, **kwargs)


def test_unknown_stream_is_refused():
    with pytest.raises(ValueError, match="unknown stream"):
        StampSynchronizer(STREAMS).add("odom", 1, None)
