"""Speed of the synthetic generator against the issue's budget: a 300-frame scene with its
fragments (640x480, noise on, 50 frames per fragment) in at most 2 minutes.

    python bench/synth_speed.py [--runs 3] [--frames 300] [--seed 0] [--index 1]

Prints each run's wall and CPU time, the median wall time, frames per second and the ratio
median / budget (below 1 meets it), with the machine's load average (the machine is shared:
under contention wall time exceeds CPU time / cores).
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from pipelines.synthetic import SynthConfig, generate_scene

BUDGET_S = 120.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--index", type=int, default=1, help="scene index (layout kind)")
    args = parser.parse_args()
    config = SynthConfig(frames=args.frames)
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.runs):
            load = os.getloadavg()[0]
            start, cpu = time.perf_counter(), time.process_time()
            result = generate_scene(Path(tmp) / f"run{run}", seed=args.seed, config=config,
                                    index=args.index)
            times.append(time.perf_counter() - start)
            print(f"run {run}: {times[-1]:.1f} s wall, {time.process_time() - cpu:.1f} s CPU "
                  f"({result.layout}, {result.num_fragments} fragments, load average "
                  f"{load:.1f} on {os.cpu_count()} cores)", flush=True)
    median = statistics.median(times)
    print(f"median {median:.1f} s for {args.frames} frames = {args.frames / median:.1f} frames/s;"
          f" ratio to the {BUDGET_S:.0f} s budget (scaled to {args.frames} frames): "
          f"{median / (BUDGET_S * args.frames / 300):.2f}")


if __name__ == "__main__":
    main()
