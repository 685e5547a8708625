"""cam.threads (ordered results on a few threads, whatever their number) and cam.heap."""

from __future__ import annotations

import gc
import multiprocessing
import threading
import time

import numpy as np
import pytest
import scipy.sparse as sp

from cam.errors import InputFileError
from cam.heap import collector_paused
from cam.threads import ENV_VAR, ordered_map, thread_count


@pytest.mark.parametrize("threads", ["1", "3"])
def test_ordered_map_yields_in_the_items_order(monkeypatch, threads):
    monkeypatch.setenv(ENV_VAR, threads)
    rng = np.random.default_rng(0)
    delays = rng.uniform(0, 0.004, 40)

    def slow_square(i):
        time.sleep(delays[i])  # later items often finish first
        return i * i, threading.current_thread().name

    out = list(ordered_map(slow_square, range(40)))
    assert [v for v, _ in out] == [i * i for i in range(40)]
    names = {name for _, name in out}
    assert (names == {threading.main_thread().name}) == (threads == "1")


def test_ordered_map_keeps_at_most_twice_the_threads_in_flight(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "2")
    started = []

    def items():
        for i in range(20):
            started.append(i)
            yield i

    it = ordered_map(lambda i: i, items())
    assert next(it) == 0
    assert len(started) == 4  # 2 threads: 4 pieces submitted before the first result
    assert list(it) == list(range(1, 20))


@pytest.mark.parametrize("text", ["0", "-2", "two", "1.5"])
def test_a_malformed_thread_count_names_the_variable(monkeypatch, text):
    monkeypatch.setenv(ENV_VAR, text)
    with pytest.raises(InputFileError, match=ENV_VAR):
        thread_count()


def test_thread_count_defaults_to_the_usable_cores(monkeypatch):
    import os

    monkeypatch.delenv(ENV_VAR, raising=False)
    assert thread_count() == max(1, min(len(os.sched_getaffinity(0)), 8))
    monkeypatch.setenv(ENV_VAR, "64")
    assert thread_count() == 8


def _child_maps(queue):
    queue.put(list(ordered_map(lambda i: i + 1, range(10))))


def test_a_forked_child_gets_threads_of_its_own(monkeypatch):
    """The parent's pool threads do not exist in a forked child: the child must start its
    own pool (with the parent's pool object it would wait for ever)."""
    monkeypatch.setenv(ENV_VAR, "2")
    assert list(ordered_map(lambda i: i, range(8))) == list(range(8))  # the parent's pool
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_child_maps, args=(queue,))
    child.start()
    child.join(30)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0
    assert queue.get(timeout=5) == list(range(1, 11))


def test_block_products_do_not_depend_on_the_thread_count(monkeypatch):
    """The moments' p x p sums are added up block by block in row order: the same bits
    on 1 thread and on 4, and equal to the products of the whole matrices."""
    import metrology.moran as mo

    monkeypatch.setattr(mo, "CHUNK_ROWS", 97)
    rng = np.random.default_rng(5)
    n, p = 3000, 40
    rows = np.repeat(np.arange(n), 4)
    first = np.minimum(np.arange(n) * p // n, p - 4)  # banded, as in a spatial order
    cols = (first[:, None] + np.arange(4)).ravel()
    X = sp.csr_array((rng.normal(size=rows.size), (rows, cols)), shape=(n, p))
    W = sp.random_array((n, n), density=0.002, random_state=rng, format="csr")
    WX = sp.csr_array(W @ X)
    WX.sort_indices()

    def run(threads):
        monkeypatch.setenv(ENV_VAR, threads)
        return mo._block_products(
            X.shape, lambda lo, hi: [X[lo:hi], WX[lo:hi]], [(0, 0), (0, 1), (1, 1)]
        )

    one, four = run("1"), run("4")
    for a, b in zip(one, four, strict=True):
        assert np.array_equal(a, b)
    ref = [(X.T @ X).toarray(), (X.T @ WX).toarray(), (WX.T @ WX).toarray()]
    for a, r in zip(one, ref, strict=True):
        np.testing.assert_allclose(a, r, rtol=1e-12, atol=1e-12)


def test_collector_paused_restores_the_collector_also_on_errors():
    assert gc.isenabled()
    with pytest.raises(RuntimeError), collector_paused():
        assert not gc.isenabled()
        raise RuntimeError("boom")
    assert gc.isenabled()
    gc.disable()
    try:
        with collector_paused():
            pass
        assert not gc.isenabled()  # it was off before: it stays off
    finally:
        gc.enable()
