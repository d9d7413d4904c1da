"""The node's newest-frame slot and single-flight shared results (no ROS)."""
import threading

from grasp_perception.ros.sync import LatestSlot, SharedResults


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


def test_shared_results_compute_once_and_wake_waiters():
    results = SharedResults()
    assert results.begin(1, 'frame 1') and not results.begin(1)  # second caller shares
    assert results.running() == {1: 'frame 1'}
    got = []
    waiter = threading.Thread(target=lambda: got.append(results.wait(1, timeout=5)))
    waiter.start()
    results.finish(1, 'one')
    waiter.join(timeout=5)
    assert got == ['one'] and results.latest() == (1, 'one')
    assert not results.begin(0)  # an older frame than a finished one: superseded
    assert results.wait(0, timeout=0) == 'one'
    assert results.running() == {}
    assert results.wait(2, timeout=0.05) is None  # not done (yet)
    assert results.begin(2)


def test_slot_claim_takes_only_the_untaken_newest():
    slot = LatestSlot()
    slot.put('a')
    assert slot.claim('a') and not slot.claim('a')
    assert slot.take(timeout=0.01) is None  # claimed: the worker does not get it
    slot.put('b')
    assert not slot.claim('a') and slot.take(timeout=0.01) == 'b'
