"""`tt1d report RUN_DIR`: paper-style plots of a run record (matplotlib, Agg backend).

Writes PNG files into ``RUN_DIR/plots`` (or ``--out``):

* ``tensor.png``   the eight tensor elements over time (normalised as recorded);
* ``outputs.png``  y1, y2 with their references yd1, yd2, the sliding surfaces s1, s2
                   and det(M) (the paper's figures of step 1);
* ``velocity.png`` v and w: commanded by the controller and as limited by the supervisor,
                   with the measured base velocity;
* ``estimate.png`` triplets, RANSAC inliers, RMS residual and degeneracy;
* ``timing.png``   histograms of the wake-up jitter and of the cycle compute time;
with the phases shaded in the time plots. The data come from ``telemetry.csv``, or from
``run.mcap`` when that is all there is (RUN_DIR may also be the ``.mcap`` file itself;
a file cut short by a crash is plotted up to the cut, with a warning). Exit 0, or 2 for
a missing / unreadable run directory or MCAP file or an output directory that cannot be
written (checked before plotting).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from pathlib import Path

import numpy as np

PHASE_COLOURS = {"bootstrap": "#fde0c5", "align": "#e0ecf8", "position": "#e5f5e0",
                 "orientation": "#f2e5f7", "hold": "#fff3b0", "fault": "#f8c8c8",
                 "done": "#eeeeee", "arming": "#f4f4f4", "idle": "#ffffff"}


def _shade_phases(ax, t: np.ndarray, phase: list[str]) -> None:
    if not len(t):
        return
    start = 0
    for i in range(1, len(t) + 1):
        if i == len(t) or phase[i] != phase[start]:
            end = t[i] if i < len(t) else t[-1]
            ax.axvspan(t[start], end, color=PHASE_COLOURS.get(phase[start], "#ffffff"),
                       alpha=0.6, lw=0)
            start = i


def _legend_phases(fig, phases: list[str]) -> None:
    import matplotlib.patches as mpatches

    seen = [p for p in dict.fromkeys(phases) if p]
    handles = [mpatches.Patch(color=PHASE_COLOURS.get(p, "#ffffff"), label=p) for p in seen]
    if handles:
        fig.legend(handles=handles, loc="upper right", fontsize=7, ncol=len(handles))


def load_columns(run_dir) -> tuple[dict[str, list], str | None]:
    """(telemetry columns, warning or None) of a run directory: its ``telemetry.csv``,
    else its ``run.mcap`` (or ``run_dir`` itself, an MCAP file). Raises
    FileNotFoundError (neither there), ValueError (unreadable, incl. `McapReadError`)."""
    from firmware_py.runtime.mcap_read import read_mcap_telemetry
    from firmware_py.runtime.records import MCAP_NAME, read_telemetry

    run_dir = Path(run_dir)
    if run_dir.is_dir() and (run_dir / "telemetry.csv").is_file():
        return read_telemetry(run_dir), None
    if run_dir.is_file() or (run_dir / MCAP_NAME).is_file():
        cols, truncated = read_mcap_telemetry(run_dir)
        return cols, None if truncated is None else f"the MCAP file ends early, {truncated}"
    raise FileNotFoundError(f"{run_dir}: not a run directory (no telemetry.csv or "
                            f"{MCAP_NAME})")


def plots_dir(run_dir) -> Path:
    """Where the plots of ``run_dir`` go without ``--out``: ``RUN_DIR/plots`` (beside
    the MCAP file when ``run_dir`` is one)."""
    run_dir = Path(run_dir)
    return (run_dir if run_dir.is_dir() else run_dir.parent) / "plots"


def render(run_dir, out_dir=None, cols: dict[str, list] | None = None) -> list[Path]:
    """Render every plot of a run directory (``cols``: its telemetry columns, default
    `load_columns`); returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from firmware_py.runtime.records import TENSOR_NAMES

    run_dir = Path(run_dir)
    if cols is None:
        cols, _ = load_columns(run_dir)
    base = run_dir if run_dir.is_dir() else run_dir.parent
    out = Path(out_dir) if out_dir else plots_dir(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(cols.get("t", []), dtype=float)
    phase = list(cols.get("phase", []))
    col = {k: np.asarray(v, dtype=float) for k, v in cols.items() if k != "phase"}
    written = []

    def save(fig, name):
        fig.tight_layout(rect=(0, 0, 1, 0.95))
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # tensor elements (paper Fig. of the normalised tensor)
    fig, axes = plt.subplots(2, 4, figsize=(12, 5), sharex=True)
    for ax, name in zip(axes.ravel(), TENSOR_NAMES, strict=True):
        _shade_phases(ax, t, phase)
        ax.plot(t, col.get(name, np.full(t.shape, np.nan)), lw=1)
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"Tensor elements - {run_dir.name}", fontsize=10, x=0.01, ha="left")
    _legend_phases(fig, phase)
    save(fig, "tensor.png")

    # outputs, references, sliding surfaces, det
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for ax in axes:
        _shade_phases(ax, t, phase)
        ax.grid(alpha=0.3)
    for k, c in (("1", "C0"), ("2", "C1")):
        axes[0].plot(t, col.get("y" + k, t * np.nan), c, lw=1, label=f"y{k}")
        axes[0].plot(t, col.get("yd" + k, t * np.nan), c + "--", lw=1, label=f"yd{k}")
        axes[1].plot(t, col.get("s" + k, t * np.nan), c, lw=1, label=f"s{k}")
    axes[2].plot(t, col.get("det", t * np.nan), "C2", lw=1, label="det(M)")
    axes[0].set_ylabel("outputs")
    axes[1].set_ylabel("sliding surfaces")
    axes[2].set_ylabel("det(M)")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Step 1: outputs and references", fontsize=10, x=0.01, ha="left")
    _legend_phases(fig, phase)
    save(fig, "outputs.png")

    # velocities
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, q, unit in ((axes[0], "v", "m/s"), (axes[1], "w", "rad/s")):
        _shade_phases(ax, t, phase)
        ax.plot(t, col.get(q + "_cmd", t * np.nan), "C7", lw=1, label=f"{q} commanded")
        ax.plot(t, col.get(q, t * np.nan), "C0", lw=1.2, label=f"{q} limited (sent)")
        ax.plot(t, col.get("fb_" + q, t * np.nan), "C3:", lw=1, label=f"{q} measured")
        ax.set_ylabel(f"{q} ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[1].set_xlabel("t (s)")
    fig.suptitle("Velocities", fontsize=10, x=0.01, ha="left")
    _legend_phases(fig, phase)
    save(fig, "velocity.png")

    # estimation quality
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for ax in axes:
        _shade_phases(ax, t, phase)
        ax.grid(alpha=0.3)
    axes[0].plot(t, col.get("n_triplets", t * np.nan), "C7", lw=1, label="triplets")
    axes[0].plot(t, col.get("inliers", t * np.nan), "C0", lw=1, label="inliers")
    axes[0].legend(fontsize=7)
    axes[1].plot(t, col.get("residual_deg", t * np.nan), "C1", lw=1)
    axes[1].set_ylabel("RMS residual (deg)")
    axes[2].plot(t, col.get("degeneracy", t * np.nan), "C2", lw=1)
    axes[2].set_ylabel("degeneracy")
    axes[2].set_xlabel("t (s)")
    fig.suptitle("Estimation", fontsize=10, x=0.01, ha="left")
    _legend_phases(fig, phase)
    save(fig, "estimate.png")

    # timing histograms
    summary = {}
    with contextlib.suppress(OSError, json.JSONDecodeError):
        summary = json.loads((base / "summary.json").read_text(encoding="utf-8"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, name, label in ((axes[0], "jitter_ms", "wake-up jitter"),
                            (axes[1], "compute_ms", "cycle compute time")):
        data = col.get(name, np.zeros(0))
        data = data[np.isfinite(data)]
        if data.size:
            ax.hist(data, bins=min(100, max(10, int(math.sqrt(data.size)))), color="C0")
            p50, p99 = np.percentile(data, [50, 99])
            ax.axvline(p99, color="C3", ls="--", lw=1, label=f"p99 {p99:.3f} ms")
            ax.axvline(p50, color="C2", ls="--", lw=1, label=f"p50 {p50:.3f} ms")
            ax.legend(fontsize=7)
            ax.set_yscale("log")
        ax.set_xlabel(f"{label} (ms)")
        ax.set_ylabel("cycles")
        ax.grid(alpha=0.3)
    timing = summary.get("timing", {}) if isinstance(summary, dict) else {}
    overrun = col.get("overrun", np.zeros(0))
    overruns = timing.get("overruns", int(np.nansum(overrun)) if overrun.size else "?")
    result = summary.get("result") if isinstance(summary, dict) else None
    ending = f"result {result}" if result else (f"final phase {phase[-1]}" if phase
                                                else "result ?")
    fig.suptitle(f"Loop timing: {overruns} overruns, {ending}", fontsize=10, x=0.01,
                 ha="left")
    save(fig, "timing.png")
    return written


def report_main(args) -> int:
    from firmware_py.app.output_paths import OutputPathError, check_output_dir

    run_dir = Path(args.run_dir)
    try:
        if args.out:
            check_output_dir(args.out, "--out")
        cols, warning = load_columns(run_dir)
    except (FileNotFoundError, OutputPathError) as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"{run_dir}: cannot read the run record: {exc}", file=sys.stderr)
        return 2
    if warning:
        print(f"{run_dir}: warning: {warning}", file=sys.stderr)
    out = Path(args.out) if args.out else plots_dir(run_dir)
    try:
        if not args.out:
            check_output_dir(out, "plots directory")
        files = render(run_dir, out, cols)
    except OutputPathError as exc:
        print(f"{exc} (choose another with --out)", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{out}: cannot write the plots: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"{run_dir}: cannot plot the run record: {exc}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="plots of a run record", description=__doc__)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by tt1d run "
                   "(or its run.mcap)")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory "
                   "(default RUN_DIR/plots)")
    p.set_defaults(func=report_main)
