"""The local engine's workers: forked from a clean fork server that loaded the flight code."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys

import pytest

from lab.engines import EngineError, make_engine, worker_context

needs_forkserver = pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods(),
                                      reason="no fork server on this platform (workers are spawned)")


@needs_forkserver
def test_local_workers_are_forked_from_the_server_and_leave_ctrl_c_to_the_parent():
    # GIVEN a local engine of two workers, started as a campaign starts it
    engine = make_engine("local", 2)
    try:
        engine.warm(os.getpid)
        # WHEN tasks ask each worker for its parent and its Ctrl-C handler
        parents = dict(engine.run_tasks(os.getppid, [()] * 4))
        handlers = dict(engine.run_tasks(signal.getsignal, [(signal.SIGINT,)] * 2))
    finally:
        engine.shutdown()
    # THEN every task ran, in workers whose parent is the fork server (not this process), which
    # ignore Ctrl-C (the parent takes it and keeps the finished flights)
    assert sorted(parents) == [0, 1, 2, 3] and os.getpid() not in parents.values()
    assert len(set(parents.values())) == 1
    assert set(handlers.values()) == {signal.SIG_IGN}
    assert worker_context().get_start_method() == "forkserver"


def test_the_servers_preload_leaves_scipy_importable():
    # GIVEN a fresh process that loads what the fork server loads (the BLAS check answered "no")
    code = ("import sys, lab.worker_preload; assert 'lab.inprocess' in sys.modules; "
            "import scipy.linalg.cython_blas as b; from scipy.linalg import solve; print(b.__name__, solve([[2.0]], [4.0])[0])")
    # WHEN it then imports SciPy's BLAS and linear algebra
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    # THEN both import and work: the hidden entry is gone after the load
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["scipy.linalg.cython_blas", "2.0"]


def test_tasks_made_before_the_workers_exist_are_all_run_in_order_of_their_index():
    # GIVEN an engine still starting its workers WHEN tasks are produced at once
    engine = make_engine("local", 1)
    try:
        engine.warm(os.getpid)
        out = dict(engine.run_tasks(abs, [(-i,) for i in range(6)]))
    finally:
        engine.shutdown()
    # THEN each task's result comes back under its own index
    assert out == {i: i for i in range(6)}


@pytest.mark.parametrize("name, workers, match", [("spark", 1, "unknown engine"),
                                                  ("local", 999, "--workers must be in 1..256")])
def test_bad_engine_settings_are_refused(name, workers, match):
    with pytest.raises(EngineError, match=match):
        make_engine(name, workers)
