"""The figure of a calibration to a record: the meter's samples against the model's flow before and after."""

from __future__ import annotations

from typing import Any

import numpy as np

from pwmctl.params import LPM
from pwmctl.reports.figures import plt


def calibration_figure(result: Any) -> Any:
    """Plot a :class:`pwmctl.identify.calibration.CalibrationResult`.

    The meter's samples, the start's and the fit's model flow over the record, and their residuals over the bins.
    """
    fig = plt.figure(figsize=(9, 7))
    axes = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    t = result.time
    axes[0].plot(t, result.measured_flow / LPM, ".", ms=1.5, color="0.6", label="turbine meter (record)")
    axes[0].plot(t, result.start_flow / LPM, lw=0.9, color="C1",
                 label=f"model at the start (residual {result.residual_rms_start / LPM:.3g} L/min RMS)")
    axes[0].plot(t, result.fitted_flow / LPM, lw=0.9, color="C0",
                 label=f"model fitted (residual {result.residual_rms / LPM:.3g} L/min RMS)")
    axes[0].set_ylabel("load flow [L/min]")
    width = result.bin_width
    bins = np.floor((t - t[0]) / width)
    _, index, counts = np.unique(bins, return_index=True, return_counts=True)
    mean = lambda q: np.add.reduceat(q, index) / counts  # noqa: E731 - the residual's bins, in time order
    axes[1].plot(t[index], (mean(result.start_flow) - mean(result.measured_flow)) / LPM, lw=0.7, color="C1",
                 label="start")
    axes[1].plot(t[index], (mean(result.fitted_flow) - mean(result.measured_flow)) / LPM, lw=0.7, color="C0",
                 label=f"fitted (bins of {1e3 * width:.3g} ms)")
    axes[1].set_ylabel("model - meter [L/min]")
    axes[-1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    title = ", ".join(f"{n} = {v:.4g} +- {e:.2g}" for n, v, e in
                      zip(result.names, result.fitted, result.standard_errors, strict=True))
    fig.suptitle(f"{result.record_source}: {title}", fontsize=8)
    fig.tight_layout()
    return fig
