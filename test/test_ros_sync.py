"""Approximate-time pairing of colour and depth, and the newest-frame slot (no ROS)."""
import threading
import time

from grasp_perception.ros.sync import ApproximateTimeSync, LatestSlot, SharedResults
import pytest

MS = 1_000_000


def test_exact_stamps_pair_in_either_order():
    sync = ApproximateTimeSync(slop_ns=0)
    assert sync.add('color', 100, 'c1') is None
    assert sync.add('depth', 100, 'd1') == (100, 'c1', 'd1')
    assert sync.add('depth', 200, 'd2') is None
    assert sync.add('color', 200, 'c2') == (200, 'c2', 'd2')
    assert sync.stats.pairs == 2 and sync.stats.dropped == 0


def test_slop_is_inclusive_and_the_closest_partner_wins():
    sync = ApproximateTimeSync(slop_ns=10 * MS)
    sync.add('depth', 0, 'd0')
    sync.add('depth', 8 * MS, 'd8')
    sync.add('depth', 19 * MS, 'd19')
    assert sync.add('color', 10 * MS, 'c10') == (10 * MS, 'c10', 'd8')
    # d0 is older than the pair and can never pair now: dropped; d19 waits.
    assert sync.stats.dropped == 1
    assert sync.add('color', 29 * MS, 'c29') == (29 * MS, 'c29', 'd19')  # |10 ms| == slop
    assert sync.add('color', 40 * MS, 'c40') is None
    assert sync.add('depth', 50 * MS + 1, 'd50') is None  # 1 ns beyond the slop


def test_queues_stay_bounded_when_one_stream_is_missing():
    sync = ApproximateTimeSync(slop_ns=MS, queue_size=4)
    for i in range(100):
        assert sync.add('color', i * 33 * MS, i) is None
    assert sync.stats.dropped == 96
    # The newest colour images are still there to pair.
    assert sync.add('depth', 99 * 33 * MS, 'd') == (99 * 33 * MS, 99, 'd')


def test_time_going_backwards_resets_instead_of_dropping_forever():
    sync = ApproximateTimeSync(slop_ns=MS)
    for t in (1000, 1033):
        sync.add('color', t * MS, t)
        sync.add('depth', t * MS, t)
    # A looped bag starts again at its first stamp.
    sync.add('color', 1000 * MS, 'again')
    assert sync.add('depth', 1000 * MS, 'again') == (1000 * MS, 'again', 'again')
    assert sync.stats.resets == 1 and sync.stats.pairs == 3


def test_configure_validates_and_trims():
    sync = ApproximateTimeSync(slop_ns=0, queue_size=10)
    for i in range(6):
        sync.add('color', i, i)
    sync.configure(slop_ns=5, queue_size=2)
    assert sync.stats.dropped == 4
    with pytest.raises(ValueError, match='slop_ns=-1'):
        sync.configure(slop_ns=-1, queue_size=2)
    with pytest.raises(ValueError, match='queue_size=0'):
        ApproximateTimeSync(slop_ns=0, queue_size=0)
    with pytest.raises(ValueError, match="got 'ir'"):
        sync.add('ir', 0, None)


def test_slot_keeps_the_newest_and_counts_drops():
    slot = LatestSlot()
    assert slot.take(timeout=0.01) is None and slot.newest() is None
    for i in range(3):
        slot.put(i)
    assert slot.take(timeout=0) == 2
    assert slot.dropped == 2 and slot.received == 3
    assert slot.take(timeout=0.01) is None  # already taken
    assert slot.newest() == 2  # still there for on-demand requests


def test_slot_wakes_a_waiting_consumer_and_closes():
    slot = LatestSlot()
    got = []
    consumer = threading.Thread(target=lambda: got.append(slot.take(timeout=10)))
    consumer.start()
    slot.put('frame')
    consumer.join(timeout=5)
    assert got == ['frame']
    waiter = threading.Thread(target=lambda: got.append(slot.take(timeout=10)))
    waiter.start()
    slot.close()
    waiter.join(timeout=5)
    assert not waiter.is_alive() and got[-1] is None


def test_messages_that_can_no_longer_pair_are_dropped_at_once():
    sync = ApproximateTimeSync(slop_ns=10, queue_size=10)
    for stamp in (100, 200, 300):
        assert sync.add('color', stamp, f'c{stamp}') is None
    # A depth image at 500: colour 100-300 can never pair (depth stamps only grow).
    assert sync.add('depth', 500, 'd500') is None
    assert sync.stats.dropped == 3 and len(sync._queues['color']) == 0
    assert sync.add('color', 505, 'c505') == (505, 'c505', 'd500')


def test_shared_results_compute_once_and_wake_waiters():
    results = SharedResults()
    assert results.begin(1) and not results.begin(1)  # second caller shares
    got = []
    waiter = threading.Thread(target=lambda: got.append(results.wait(1, timeout=5)))
    waiter.start()
    results.finish(1, 'one')
    waiter.join(timeout=5)
    assert got == ['one'] and results.latest() == (1, 'one')
    assert not results.begin(0)  # an older frame than a finished one: superseded
    assert results.wait(0, timeout=0) == 'one'
    assert results.wait(2, timeout=0) is None  # nobody computes 2
    assert results.begin(2)


def test_slot_claim_takes_only_the_untaken_newest():
    slot = LatestSlot()
    slot.put('a')
    assert slot.claim('a') and not slot.claim('a')
    assert slot.take(timeout=0.01) is None  # claimed: the worker does not get it
    slot.put('b')
    assert not slot.claim('a') and slot.take(timeout=0.01) == 'b'


def test_unpaired_messages_expire_by_arrival_time():
    sync = ApproximateTimeSync(slop_ns=10, queue_size=10, max_wait_s=0.05)
    sync.add('color', 10 ** 12, 'far future')  # no depth will ever come near it
    time.sleep(0.1)
    assert sync.add('color', 100, 'c100') is None
    assert sync.stats.dropped == 1 and [e[1] for e in sync._queues['color']] == ['c100']
    with pytest.raises(ValueError, match='max_wait_s=0 must be > 0'):
        ApproximateTimeSync(slop_ns=10, max_wait_s=0)
