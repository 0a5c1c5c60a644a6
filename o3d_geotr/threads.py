"""Thread counts that degrade gracefully on a busy machine.

torch's CPU kernels run on an OpenMP team. When another process holds a core, a team as wide
as the machine waits at every barrier for a member the scheduler has put aside, and a call
then takes many times its one-thread time (`bench/pair_speed.py --load` measures it). So each
call uses as many threads as there are cores no other process is running on (`idle_cores`),
never more than torch is set to (`torch.set_num_threads` stays the cap), for torch and for
Open3D's TBB alike (`thread_limit`). This process's own threads (an OpenMP team still
spinning after the last call) do not count as load.

OpenMP keeps its own wait policy (spin, then sleep): sleeping at once (OMP_WAIT_POLICY=PASSIVE)
would protect a call against load that starts while it runs, but costs every call on an idle
machine about 1.7x, one wake-up per parallel region.

Results do not depend on the thread count (a test compares 1 and 2 threads bit for bit).
"""
from __future__ import annotations

import contextlib
import numbers
import os
import statistics
import time
from pathlib import Path
from typing import Iterator

import open3d as o3d
import torch

AUTO = "auto"
LOADAVG = "/proc/loadavg"
OWN_TASKS = Path("/proc/self/task")
# Samples of the running-task count per decision, and the pause between them: a median over
# ~10 ms is steady against one task waking for a moment.
LOAD_SAMPLES = 5
LOAD_SAMPLE_PAUSE_S = 0.002


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def _running_tasks() -> int | None:
    """Tasks running or ready to run machine-wide now (/proc/loadavg), the caller included;
    None where the OS does not say."""
    try:
        with open(LOADAVG) as handle:
            return int(handle.read().split()[3].split("/")[0])
    except (OSError, IndexError, ValueError):
        return None


def _own_running_threads() -> int:
    """Threads of this process running or ready to run now, the caller included (at least 1)."""
    running = 0
    for stat in OWN_TASKS.glob("*/stat"):
        try:
            running += stat.read_text().rsplit(")", 1)[1].split()[0] == "R"
        except (OSError, IndexError):   # a thread that ended while we looked
            continue
    return max(1, running)


def busy_cores() -> int:
    """Cores other processes keep busy now: the median of a few samples of the running-task
    count, less this process's running threads; the 1-minute load average where
    /proc/loadavg is missing."""
    samples = []
    for i in range(LOAD_SAMPLES):
        if i:
            time.sleep(LOAD_SAMPLE_PAUSE_S)
        count = _running_tasks()
        if count is None:
            return round(os.getloadavg()[0]) if hasattr(os, "getloadavg") else 0
        samples.append(count - _own_running_threads())
    return max(0, round(statistics.median(samples)))


def idle_cores() -> int:
    """Usable cores no other task is running on (at least 1)."""
    return max(1, usable_cores() - busy_cores())


def call_threads(threads: int | str | None) -> int | None:
    """torch threads for one call: `threads` when a number, None (torch as set) for None, and
    for "auto" the idle cores, at most torch's current setting."""
    if threads is None:
        return None
    if threads == AUTO:
        return min(torch.get_num_threads(), idle_cores())
    return int(threads)


def check_threads(threads) -> int | str | None:
    """`threads` if it is "auto", None or a whole number >= 1, else ValueError."""
    if threads is None or threads == AUTO:
        return threads
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
        raise ValueError(f"threads must be 'auto' (the idle cores), None (torch's own setting) "
                         f"or a whole number >= 1, got {threads!r}")
    return int(threads)


def _open3d_limit():
    """Open3D's (get, set) of its TBB thread limit, or None where this Open3D has none."""
    get = getattr(o3d.utility, "get_max_threads", None)
    put = getattr(o3d.utility, "set_max_threads", None)
    return (get, put) if get and put else None


@contextlib.contextmanager
def thread_limit(count: int | None) -> Iterator[None]:
    """torch's intra-op threads and Open3D's (TBB) set to `count` inside the block (None: left
    alone), and restored after it."""
    if count is None:
        yield
        return
    open3d_limit = _open3d_limit()
    previous = torch.get_num_threads(), open3d_limit[0]() if open3d_limit else None
    torch.set_num_threads(count)
    if open3d_limit:
        open3d_limit[1](count)
    try:
        yield
    finally:
        torch.set_num_threads(previous[0])
        if open3d_limit:
            open3d_limit[1](previous[1])
