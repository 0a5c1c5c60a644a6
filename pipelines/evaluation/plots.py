"""The trajectory evaluation's picture (matplotlib, drawn off-screen): the true and the
aligned estimated camera paths seen from above, and the position error over time, as evo's
`evo_ape --plot` shows them."""
from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

from pipelines.atomic import atomic_path

matplotlib.use("Agg")
from matplotlib import pyplot  # noqa: E402  (after choosing the off-screen back-end)


def ground_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two coordinate axes with the widest spread of `positions`: the floor plane of a
    hand-held scan, whichever axis its convention points up (Open3D: y, TUM: z)."""
    spread = np.ptp(positions, axis=0)
    first, second = sorted(np.argsort(spread)[1:])
    return int(first), int(second)


def write_trajectory_plot(path: Path, timestamps: np.ndarray, estimated: np.ndarray,
                          ground_truth: np.ndarray, errors: np.ndarray, title: str) -> None:
    """PNG at `path` (written atomically): paths from above (metres) and error over time (mm)."""
    axis_a, axis_b = ground_axes(ground_truth)
    names = "xyz"
    figure, (top, curve) = pyplot.subplots(1, 2, figsize=(12, 5), dpi=100,
                                           gridspec_kw={"width_ratios": [1, 1.3]})
    top.plot(ground_truth[:, axis_a], ground_truth[:, axis_b], "-", color="0.3", lw=1.5,
             label="ground truth")
    top.plot(estimated[:, axis_a], estimated[:, axis_b], "-", color="tab:blue", lw=1.2,
             label="estimated (aligned)")
    top.plot(*ground_truth[0, [axis_a, axis_b]], "o", color="tab:green", label="start")
    top.set(xlabel=f"{names[axis_a]} (m)", ylabel=f"{names[axis_b]} (m)", aspect="equal",
            title="camera positions, seen from above")
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize=8)
    rmse = float(np.sqrt(np.mean(errors ** 2)))
    seconds = np.asarray(timestamps) - timestamps[0]
    curve.plot(seconds, errors * 1000, color="tab:red", lw=1.0, label="position error")
    curve.axhline(rmse * 1000, color="0.2", ls="--", lw=1.0, label=f"RMSE {rmse * 1000:.1f} mm")
    curve.axhline(float(np.median(errors)) * 1000, color="0.5", ls=":", lw=1.0,
                  label=f"median {np.median(errors) * 1000:.1f} mm")
    curve.set(xlabel="time (s)", ylabel="absolute position error (mm)", ylim=(0, None),
              title="absolute trajectory error after rigid alignment")
    curve.grid(alpha=0.3)
    curve.legend(loc="upper left", fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp)
    pyplot.close(figure)
