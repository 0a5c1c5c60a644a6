"""Stage 1 (fragments) in worker processes vs one process, same frames, same run.

The first `--frames` frames of an RGB-D folder (default: the embedded demo sequence) are
reconstructed with `python_multi_threading` false and true (one worker per core, at most one
per fragment), `--repeats` times each, alternating; prints the median fragments-stage seconds
of each, the speed-up, and whether the fragment files are byte-identical.

    python bench/fragment_workers.py --frames 60 --fragment 30 --repeats 2
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines import reconstruct  # noqa: E402
from pipelines.reconstruction.demo import demo_sequence  # noqa: E402


def first_frames(source: Path, frames: int, folder: Path) -> Path:
    """A folder with links to `source`'s first `frames` colour/depth pairs and intrinsics."""
    for kind in ("color", "depth"):
        (folder / kind).mkdir(parents=True)
        for path in sorted((source / kind).iterdir())[:frames]:
            (folder / kind / path.name).symlink_to(path)
    (folder / "camera_intrinsic.json").symlink_to(source / "camera_intrinsic.json")
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--input", type=Path, help="RGB-D folder (default: the demo sequence)")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--fragment", type=int, default=30, help="n_frames_per_fragment")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    source = args.input or demo_sequence()
    seconds: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        frames = first_frames(source, args.frames, work / "frames")
        for repeat in range(args.repeats):
            for parallel in (False, True):
                out = work / f"{parallel}_{repeat}"
                report = reconstruct(frames, out, {
                    "global_registration": "fpfh-ransac", "python_multi_threading": parallel,
                    "n_frames_per_fragment": args.fragment}, progress=False)
                seconds[parallel].append(report["stages"]["fragments"]["seconds"])
                workers = report["stages"]["fragments"]["workers"]
        same = all(path.read_bytes() == (work / "True_0" / "fragments" / path.name).read_bytes()
                   for path in sorted((work / "False_0" / "fragments").iterdir()))
    one, many = statistics.median(seconds[False]), statistics.median(seconds[True])
    print(f"| {args.frames} frames, fragments of {args.fragment} | {os.cpu_count()} cores | "
          f"1 process {one:.1f} s | {workers} workers {many:.1f} s | speed-up {one / many:.2f}x "
          f"| fragment files identical: {same} |")


if __name__ == "__main__":
    main()
