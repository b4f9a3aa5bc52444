"""The paper's figures (section V, Figs. 2-4) from simulation traces, as PNG files.

    paths.png    robot paths on the x-z plane (Fig. 2a), target at the origin
    states.png   x, z (m) and phi (deg) against time (Fig. 2b)
    outputs.png  outputs y1 = T112 + T121, y2 = T212 + T221 of the normalised tensor (Fig. 3a)
    inputs.png   v (m/s) and w (rad/s) against time (Fig. 3b)
    tensor.png   elements of T1 (T111, T112, T121, T122) of the normalised tensor (Fig. 4);
                 in bearings mode the estimate (sign aligned with the truth) over the truth

matplotlib runs on the Agg backend (headless, no display needed).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np

from firmware_py.core.tensor import IDX

if TYPE_CHECKING:  # the simulated run's result type
    from firmware_py.app.closed_loop import SimulationResult

FIGURES = ("paths", "states", "outputs", "inputs", "tensor")


def _label(r: SimulationResult) -> str:
    x, z, phi = r.initial
    return f"({x:g}, {z:g}, {np.degrees(phi):.4g}\N{DEGREE SIGN})"


def _flat(T: np.ndarray) -> np.ndarray:
    return T.reshape(T.shape[0], 8)


def write_figures(results: Sequence[SimulationResult], out_dir, dpi: int = 110) -> list[Path]:
    """Write the five figures for one or more runs (each with a trace) into out_dir
    (created if needed); returns the paths written. Raises ValueError for runs without a
    trace (run with record=True)."""
    runs = list(results)
    if not runs:
        raise ValueError("no runs to plot")
    if any(r.trace is None for r in runs):
        raise ValueError("every run needs a trace (simulate with record=True)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    styles = ["-", "--", "-.", ":"]

    def save(fig, name):
        p = out / f"{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        written.append(p)

    # paths
    fig, ax = plt.subplots(figsize=(5, 5))
    for i, r in enumerate(runs):
        p = r.trace.pose
        ax.plot(p[:, 0], p[:, 1], styles[i % 4], label=_label(r))
        ax.plot(p[0, 0], p[0, 1], "o", color=ax.lines[-1].get_color())
    ax.plot(0.0, 0.0, "k*", ms=12, label="target")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Paths")
    save(fig, "paths")

    # states
    fig, axes = plt.subplots(3, 1, figsize=(6, 6), sharex=True)
    for i, r in enumerate(runs):
        tr = r.trace
        for ax, col, scale in zip(axes, range(3), (1.0, 1.0, 180.0 / np.pi), strict=True):
            ax.plot(tr.t, tr.pose[:, col] * scale, styles[i % 4], label=_label(r))
    for ax, name in zip(axes, ("x (m)", "z (m)", "phi (deg)"), strict=True):
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    axes[0].legend(fontsize=7)
    axes[0].set_title("States")
    save(fig, "states")

    # outputs
    fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    for i, r in enumerate(runs):
        tr = r.trace
        Tn = _flat(tr.normalised("est" if r.tensor == "bearings" else "true"))
        y1 = Tn[:, IDX["112"]] + Tn[:, IDX["121"]]
        y2 = Tn[:, IDX["212"]] + Tn[:, IDX["221"]]
        axes[0].plot(tr.t, y1, styles[i % 4], label=_label(r))
        axes[1].plot(tr.t, y2, styles[i % 4], label=_label(r))
    axes[0].set_ylabel("y1 = T112 + T121")
    axes[1].set_ylabel("y2 = T212 + T221")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[0].set_title("Outputs (normalised tensor)")
    save(fig, "outputs")

    # inputs
    fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    for i, r in enumerate(runs):
        tr = r.trace
        axes[0].plot(tr.t, tr.v, styles[i % 4], lw=0.8, label=_label(r))
        axes[1].plot(tr.t, tr.w, styles[i % 4], lw=0.8, label=_label(r))
    axes[0].set_ylabel("v (m/s)")
    axes[1].set_ylabel("w (rad/s)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[0].set_title("Inputs")
    save(fig, "inputs")

    # tensor elements of T1
    fig, axes = plt.subplots(2, 2, figsize=(7, 5), sharex=True)
    for i, r in enumerate(runs):
        tr = r.trace
        true = _flat(tr.normalised("true"))
        est = _flat(tr.normalised("est")) if r.tensor == "bearings" else None
        for ax, name in zip(axes.ravel(), ("111", "112", "121", "122"), strict=True):
            line, = ax.plot(tr.t, true[:, IDX[name]], styles[i % 4], label=_label(r))
            if est is not None:
                ax.plot(tr.t, est[:, IDX[name]], ".", ms=1.5, color=line.get_color(), alpha=0.5)
            ax.set_title(f"T{name}", fontsize=9)
            ax.grid(True, alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=7)
    save(fig, "tensor")
    return written
