"""jaxhand.parallel: independent items side by side on the CPU's threads, in order, nested
calls that never wait on work nobody runs, and the thread count from the environment."""

import threading
import time

import pytest

from jaxhand import JaxhandError
from jaxhand.parallel import thread_map, threads, workers


def _recorder():
    lock = threading.Lock()
    state = {"active": 0, "peak": 0, "threads": set()}

    def run(x, pause=0.02):
        with lock:
            state["active"] += 1
            state["peak"] = max(state["peak"], state["active"])
            state["threads"].add(threading.get_ident())
        time.sleep(pause)
        with lock:
            state["active"] -= 1
        return x * x

    return state, run


@pytest.mark.parametrize("n", [1, 2, 3])
def test_results_come_in_the_items_order(n):
    state, run = _recorder()
    with threads(n):
        assert thread_map(run, range(7)) == [x * x for x in range(7)]
    assert len(state["threads"]) == n  # the caller's thread and n - 1 pool threads
    assert state["peak"] == n


def test_a_new_key_runs_its_first_item_alone():
    order = []
    lock = threading.Lock()

    def run(x):
        with lock:
            order.append(("start", x))
        time.sleep(0.02)
        with lock:
            order.append(("end", x))
        return x

    key = ("test", time.perf_counter())
    with threads(2):
        assert thread_map(run, range(4), key=key) == [0, 1, 2, 3]
        assert order[:2] == [("start", 0), ("end", 0)]  # compiled once before the others start
        order.clear()
        thread_map(run, range(4), key=key)
    assert order[1] != ("end", 0)  # a known key: the first item has company


def test_nested_maps_finish_and_share_the_pool():
    state, run = _recorder()

    def outer(x):
        return sum(thread_map(lambda y: run(y, 0.005), range(x, x + 3)))

    with threads(2):
        got = thread_map(outer, range(5))
    assert got == [sum(y * y for y in range(x, x + 3)) for x in range(5)]
    assert state["peak"] <= 2 and len(state["threads"]) == 2  # the caller's thread and the pool's one


def test_an_item_that_raises_raises_in_the_caller():
    def run(x):
        if x == 3:
            raise ValueError("item 3")
        return x

    with threads(2), pytest.raises(ValueError, match="item 3"):
        thread_map(run, range(6))
    # The caller's own item fails: the items no thread has started are not run.
    started = []

    def first_fails(x):
        started.append(x)
        if x == 0:
            time.sleep(0.05)
            raise ValueError("item 0")
        time.sleep(0.05)
        return x

    with threads(2), pytest.raises(ValueError, match="item 0"):
        thread_map(first_fails, range(8))
    time.sleep(0.6)  # long enough for the other seven to have run one after the other
    assert len(started) <= 4, started


def test_the_thread_count_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("JAXHAND_THREADS", "1")
    assert workers() == 1
    monkeypatch.setenv("JAXHAND_THREADS", "3")
    assert workers() == 3
    with threads(2):
        assert workers() == 2
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("JAXHAND_THREADS", bad)
        with pytest.raises(JaxhandError, match="JAXHAND_THREADS"):
            workers()
    with pytest.raises(JaxhandError):
        with threads(0):
            pass
