"""utils.signals_held: an interrupt during a compiled library's import waits until the import is done."""
import os
import signal
import threading
import time

import pytest

from cider_pipeline.utils import signals_held


def busy_python(n=2000):
    """Python calls, each a point where Python runs a pending signal handler (as an import does)."""
    return sum((lambda i: i)(i) for i in range(n))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_inside_the_block_arrives_after_it(sig):
    def raise_interrupt(signum, frame):  # cider's SIGTERM handler (cli/entry.py)
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, raise_interrupt)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)  # as the CLI sets it (a background
    try:                                                                  # job starts with SIGINT ignored)
        finished = False
        with pytest.raises(KeyboardInterrupt):
            with signals_held():
                os.kill(os.getpid(), sig)
                busy_python()
                time.sleep(0.05)
                busy_python()
                finished = True  # the block ran to its end: the interrupt came after it
        assert finished
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)


def test_a_handler_a_library_replaced_is_set_again():
    def mine(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, mine)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)  # as the CLI sets it
    try:
        with signals_held():
            signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as glog's install does, in C
        assert signal.getsignal(signal.SIGTERM) is mine
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert not (signal.pthread_sigmask(signal.SIG_BLOCK, []) & {signal.SIGINT, signal.SIGTERM})
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)


def test_without_a_signal_nothing_happens_and_other_threads_are_left_alone():
    with signals_held():
        busy_python()
    errors = []

    def worker():
        try:
            with signals_held():  # not the main thread: signals cannot be set there; nothing done
                busy_python()
        except Exception as e:  # noqa: BLE001 (reported below)
            errors.append(e)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert errors == []
