"""The simulator process (app/simproc.py): started on a free port, stopped by pid, and nothing of it left behind."""

from __future__ import annotations

import os
import threading
import time

import pytest

from app.simproc import SimulatorProcess

#: Wall seconds the pump threads may take to see the end of a stopped simulator's output.
SETTLE_S = 5.0


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.slow
def test_a_stopped_simulator_leaves_no_descriptor_or_thread_behind() -> None:
    """Its stdout and stderr pipes are closed once it has gone, even while the object lives on (a soak or a test
    session starts many): before, each kept two descriptors open until it was garbage collected."""
    fds, threads = _fds(), threading.active_count()
    kept = []
    for _ in range(2):
        sim = SimulatorProcess("kinematic", "SW", speedup=10.0, seed=0, wind="calm")
        assert sim.start().startswith("tcp:127.0.0.1:")
        assert _fds() > fds  # its pipes
        sim.stop()
        assert sim.proc is not None and sim.proc.returncode is not None
        kept.append(sim)
    deadline = time.monotonic() + SETTLE_S
    while (_fds(), threading.active_count()) != (fds, threads) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert (_fds(), threading.active_count()) == (fds, threads)
    assert all(s.pid > 0 for s in kept)
