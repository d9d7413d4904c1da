"""Approximate-time pairing of colour and depth, shared by the node and ``process`` (no ROS)."""
import time

from grasp_perception.sync import ApproximateTimeSync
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


def test_messages_that_can_no_longer_pair_are_dropped_at_once():
    sync = ApproximateTimeSync(slop_ns=10, queue_size=10)
    for stamp in (100, 200, 300):
        assert sync.add('color', stamp, f'c{stamp}') is None
    # A depth image at 500: colour 100-300 can never pair (depth stamps only grow).
    assert sync.add('depth', 500, 'd500') is None
    assert sync.stats.dropped == 3 and len(sync._queues['color']) == 0
    assert sync.add('color', 505, 'c505') == (505, 'c505', 'd500')


def test_unpaired_messages_expire_by_arrival_time():
    sync = ApproximateTimeSync(slop_ns=10, queue_size=10, max_wait_s=0.05)
    sync.add('color', 10 ** 12, 'far future')  # no depth will ever come near it
    time.sleep(0.1)
    assert sync.add('color', 100, 'c100') is None
    assert sync.stats.dropped == 1 and [e[1] for e in sync._queues['color']] == ['c100']
    with pytest.raises(ValueError, match='max_wait_s=0 must be > 0'):
        ApproximateTimeSync(slop_ns=10, max_wait_s=0)


def test_every_drop_is_reported_and_bags_have_no_expiry():
    dropped = []
    sync = ApproximateTimeSync(slop_ns=10, queue_size=2, max_wait_s=None,
                               on_drop=lambda *args: dropped.append(args))
    sync.add('color', 10 ** 12, 'far future')
    time.sleep(0.01)  # no clock: a bag read slowly pairs as one read fast
    for stamp in (100, 200):
        sync.add('color', stamp, f'c{stamp}')
    assert dropped == [('color', 10 ** 12, 'far future')]  # the queue holds two
    assert sync.add('depth', 205, 'd205') == (200, 'c200', 'd205')
    assert dropped[-1] == ('color', 100, 'c100')  # older than the pair
    sync.add('depth', 300, 'd300')
    sync.drain()
    assert dropped[-1] == ('depth', 300, 'd300') and sync.stats.dropped == len(dropped) == 3
