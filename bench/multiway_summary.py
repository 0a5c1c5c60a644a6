"""Back-end comparison over several multiway runs (e.g. one per config seed).

A single multiway run compares back-ends by one ATE each, but the seed (RANSAC's samples,
GeoTransformer's orientation passes) moves which loop closures pass the weak-edge rule, and
with them the ATE by millimetres. This reads the `--output` JSON files of several
`bench/multiway.py` runs and prints, per sequence and back-end, the ATE of each run, mean and
standard deviation, and per sequence geotransformer's paired difference to the best
classical back-end of the same run (negative: geotransformer better).

    python bench/multiway_summary.py /work/runs/mw5_s0/results.json /work/runs/mw5_s1/results.json
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def ate_table(runs: list[dict]) -> dict[str, dict[str, list[float]]]:
    """sequence -> back-end -> ATE (m) of each run that has it."""
    table: dict[str, dict[str, list[float]]] = {}
    for run in runs:
        for sequence, rows in run.items():
            for backend, row in rows.items():
                if "ate_rmse" in row:
                    table.setdefault(sequence, {}).setdefault(backend, []).append(row["ate_rmse"])
    return table


def paired_differences(runs: list[dict], sequence: str) -> list[float]:
    """geotransformer's ATE minus the best classical back-end's, per run that has both."""
    differences = []
    for run in runs:
        rows = run.get(sequence, {})
        learned = rows.get("geotransformer", {}).get("ate_rmse")
        classical = [r["ate_rmse"] for b, r in rows.items()
                     if b != "geotransformer" and "ate_rmse" in r]
        if learned is not None and classical:
            differences.append(learned - min(classical))
    return differences


def spread(values: list[float], signed: bool = False) -> str:
    """'mean ± sd' in mm (sd only from two values on); `signed`: always show the sign."""
    mean = f"{statistics.fmean(values) * 1000:{'+' if signed else ''}.2f}"
    return f"{mean} ± {statistics.stdev(values) * 1000:.2f}" if len(values) > 1 else mean


def summary(runs: list[dict]) -> str:
    """Markdown: one row per sequence and back-end, then the paired differences."""
    lines = ["| sequence | back-end | runs | ATE per run (mm) | mean ± sd (mm) |",
             "|---|---|---|---|---|"]
    table = ate_table(runs)
    for sequence, rows in table.items():
        for backend, values in rows.items():
            per_run = " / ".join(f"{v * 1000:.2f}" for v in values)
            lines.append(f"| {sequence} | {backend} | {len(values)} | {per_run} | "
                         f"{spread(values)} |")
    lines += ["", "| sequence | geotransformer - best classical, per run (mm) | mean ± sd (mm) |",
              "|---|---|---|"]
    for sequence in table:
        differences = paired_differences(runs, sequence)
        if differences:
            per_run = " / ".join(f"{d * 1000:+.2f}" for d in differences)
            lines.append(f"| {sequence} | {per_run} | {spread(differences, signed=True)} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", type=Path,
                        help="results JSON files written by bench/multiway.py --output")
    args = parser.parse_args()
    runs = []
    for path in args.results:
        try:
            runs.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as error:
            raise SystemExit(f"cannot read multiway results {path}: {error}") from None
    print(summary(runs))


if __name__ == "__main__":
    main()
