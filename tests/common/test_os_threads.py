"""``common.os_threads.thread_ids``: every OS thread of the process, a new one included."""

from __future__ import annotations

import threading

from common.os_threads import thread_ids


def test_thread_ids_list_this_thread_and_a_started_one():
    started, done = threading.Event(), threading.Event()
    t = threading.Thread(target=lambda: (started.set(), done.wait(5.0)))
    t.start()
    started.wait(5.0)
    try:
        ids = thread_ids()
        assert threading.get_native_id() in ids
        assert t.native_id in ids
    finally:
        done.set()
        t.join()
