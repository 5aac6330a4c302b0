"""Signals held over work that must not be cut half-way (services.bus.common.signals_held, hil.warm).

A first numba compilation interrupted by a handler that raised or exited crashed processes (SIGSEGV) in
clean-clone runs; the compiled functions are therefore built with SIGINT and SIGTERM held, and the signal
acts once they are whole.
"""
import os
import signal
import threading
import time

import numpy as np
import pytest
from numba import njit

from services.bus.common import signals_held


def test_a_signal_during_the_block_is_raised_after_it_to_the_handler_before_it():
    seen = []
    old = signal.signal(signal.SIGUSR1, lambda s, f: seen.append(("after", s)))
    try:
        with signals_held((signal.SIGUSR1,)):
            os.kill(os.getpid(), signal.SIGUSR1)
            os.kill(os.getpid(), signal.SIGUSR1)
            time.sleep(0.05)
            assert seen == []  # held, not handled
        assert seen == [("after", signal.SIGUSR1)]  # delivered once the block ended (each kind once)
    finally:
        signal.signal(signal.SIGUSR1, old)


def test_a_sigint_during_a_first_numba_compilation_lets_it_finish_then_interrupts():
    # A function numba has never compiled (a fresh closure: nothing cached), SIGINT sent from another thread
    # while it compiles: the compiled function is whole and right, and KeyboardInterrupt comes after the block.
    scale = float(np.random.default_rng().integers(2, 9))

    @njit
    def fresh(x):
        s = 0.0
        for i in range(x.size):
            s += np.sin(x[i]) * scale
        return s

    x = np.linspace(0.0, 1.0, 11)
    fired = threading.Event()

    def fire():
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)
        fired.set()

    # Python's own SIGINT handler, whatever this process inherited (a shell's background job starts with SIGINT ignored)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=fire).start()
        result = None
        with pytest.raises(KeyboardInterrupt):
            with signals_held():
                t0 = time.perf_counter()
                result = fresh(x)
                compile_s = time.perf_counter() - t0
                assert fired.wait(5)
    finally:
        signal.signal(signal.SIGINT, old)
    assert compile_s > 0.05  # the signal came while it compiled
    assert result == pytest.approx(float(np.sin(x).sum() * scale), rel=1e-12)


def test_outside_the_main_thread_it_holds_nothing_and_raises_nothing():
    out = []

    def work():
        with signals_held():
            out.append("ran")

    t = threading.Thread(target=work)
    t.start()
    t.join(10)
    assert out == ["ran"]
