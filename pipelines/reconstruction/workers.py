"""Worker processes for the "fragments" stage (Open3D's `python_multi_threading`): fragments are
independent, so each is made in its own process, one per core.

Processes are spawned, not forked: a fork after torch or OpenMP have started threads can
deadlock. Each worker's OpenMP gets cpu_count / workers threads (unless OMP_NUM_THREADS is
set), so workers and Open3D's own threads do not oversubscribe the cores. On Linux a
worker dies with the pipeline process, even when that is killed: an interrupted run leaves
no orphan still making fragments (the rerun resumes from the marked ones).
"""
from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Iterator


PR_SET_PDEATHSIG = 1   # prctl option: the signal a process gets when its parent dies


def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def worker_count(tasks: int) -> int:
    """Workers for `tasks` independent tasks: one per core, at most one per task."""
    return max(1, min(os.cpu_count() or 1, tasks))


@contextlib.contextmanager
def process_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A spawn-context pool of `workers` processes whose OpenMP shares the cores; on an
    error in the caller, tasks not yet started are cancelled."""
    previous = os.environ.get("OMP_NUM_THREADS")
    if previous is None:
        os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_die_with_parent)
    try:
        yield pool
    finally:        # after an error, tasks not yet started are dropped; else none are left
        pool.shutdown(wait=True, cancel_futures=True)
        if previous is None:
            os.environ.pop("OMP_NUM_THREADS", None)
