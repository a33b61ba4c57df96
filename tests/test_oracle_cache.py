"""The label cache's read path under threads."""

import sqlite3
import threading

import pytest

from rlvlmf_jax.oracle.cache import LabelCache

SLOW = ("WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c WHERE x < 3000000) "
        "SELECT count(*) FROM c")  # about a second of SQLite work


def test_a_lookup_does_not_wait_for_another_threads_read(tmp_path):
    # With one read connection behind one lock, every lookup queued behind the others
    # (and behind their wait for the GIL): 64 worker threads made a 50 us lookup ~10 ms.
    with LabelCache(tmp_path / "c.sqlite") as cache:
        slow = threading.Thread(target=cache._read, args=(SLOW,))
        slow.start()
        threading.Event().wait(0.05)  # let the slow read get going
        assert cache.get("no such key") is None
        assert slow.is_alive()  # answered while the slow read was still running
        slow.join()


def test_readers_of_ended_threads_are_closed_and_close_closes_all(tmp_path):
    cache = LabelCache(tmp_path / "c.sqlite")
    for _ in range(5):  # five short-lived threads, one after the other
        t = threading.Thread(target=cache.get, args=("k",))
        t.start()
        t.join()
    assert len(cache._readers) == 1  # only the last one's connection is still open
    assert cache.get("k") is None
    cache.close()
    with pytest.raises(sqlite3.ProgrammingError):
        cache.get("k")
    errors = []

    def late_reader():  # a thread that never read before gets no new connection either
        try:
            cache.get("k")
        except sqlite3.ProgrammingError as err:
            errors.append(err)

    t = threading.Thread(target=late_reader)
    t.start()
    t.join()
    assert len(errors) == 1
