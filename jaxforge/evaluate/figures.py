"""Figures of an evaluation (PNG, matplotlib from the ``plot`` extra; numpy in, no JAX).

* :func:`plot_training_curve` - mean return and desired-window fraction of the last 100 episodes
  against env steps, one line per seed, min-max band and median over seeds (paper Figs. 2-3);
* :func:`plot_finetune_curve` - the gradient fine-tuning's objective and desired fraction per step;
* :func:`plot_exit_per_piece` - exit temperature per piece index: median and 5-95 % band over the
  episodes, required window in red dashes, desired in blue dashes, one panel per controller (Figs. 4-5);
* the temperature over position and time of one episode is :func:`jaxforge.twin.plot.plot_position_time`.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from jaxforge.twin.plot import _pyplot
from jaxforge.twin.spec import SPEC


def plot_training_curve(csv_path: Path, out_png: Path):
    """Training curve from a run's progress.csv; returns the path, or None with no rows."""
    plt = _pyplot()
    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return None
    seeds = sorted({int(r["seed"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), layout="constrained")
    for key, ax, label in (("return_100", axes[0], "mean return, last 100 episodes"),
                           ("desired_100", axes[1], "pieces in 1060-1080 C, last 100 episodes")):
        per_seed = []
        for s in seeds:
            rs = [r for r in rows if int(r["seed"]) == s]
            x = np.array([float(r["env_steps"]) for r in rs])
            y = np.array([float(r[key]) if r[key] not in ("", "nan") else np.nan for r in rs])
            per_seed.append((x, y))
            ax.plot(x / 1e6, y, lw=0.8, alpha=0.5 if len(seeds) > 1 else 1.0,
                    label=f"seed {s}" if len(seeds) <= 8 else None)
        if len(seeds) > 1:
            n = min(len(x) for x, _ in per_seed)
            ys = np.stack([y[:n] for _, y in per_seed])
            x = per_seed[0][0][:n] / 1e6
            seen = np.any(np.isfinite(ys), axis=0)  # updates before any episode ended have no statistics
            if seen.any():
                ys, x = ys[:, seen], x[seen]
                ax.fill_between(x, np.nanmin(ys, 0), np.nanmax(ys, 0), alpha=0.2, label="seeds min-max")
                ax.plot(x, np.nanmedian(ys, 0), color="k", lw=1.5, label="median")
            ax.legend(fontsize=8)
        ax.set_xlabel("environment steps (M)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].axhline(0.99, color="tab:blue", ls="--", lw=1)
    fig.suptitle("Training curve")
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def plot_exit_per_piece(records: dict, out_png: Path, title: str = "", spec=SPEC):
    """``records``: controller name -> (episodes, pieces) exit temperatures (C, NaN where not cut)."""
    plt = _pyplot()
    names = list(records)
    cols = min(3, len(names))
    rows = int(np.ceil(len(names) / cols))
    # At least 7.5 in wide: the title (the windows) must fit above a single panel too.
    fig, axes = plt.subplots(rows, cols, figsize=(max(4.6 * cols, 7.5), 3.4 * rows), sharey=True, squeeze=False,
                             layout="constrained")
    lo = spec.required_low - 25
    hi = spec.required_high + 25
    for ax, name in zip(axes.flat, names):
        t = np.asarray(records[name], np.float64)
        piece = np.arange(1, t.shape[1] + 1)
        with np.errstate(all="ignore"):
            med = np.nanmedian(t, 0)
            p5, p95 = np.nanpercentile(t, 5, 0), np.nanpercentile(t, 95, 0)
        ax.fill_between(piece, p5, p95, color="tab:orange", alpha=0.3, label="5-95 %")
        ax.plot(piece, med, color="tab:orange", lw=1.6, label="median")
        for v in (spec.required_low, spec.required_high):
            ax.axhline(v, color="tab:red", ls="--", lw=1)
        for v in (spec.desired_low, spec.desired_high):
            ax.axhline(v, color="tab:blue", ls="--", lw=1)
        outside = np.sum(np.isfinite(t) & ((t < lo) | (t > hi)))
        ax.set_title(name + (f"  ({outside} pieces off the axis)" if outside else ""), fontsize=10)
        ax.set_ylim(lo, hi)
        ax.set_xlabel("piece index (head to tail)")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("exit temperature (C)")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8, loc="lower left")
    fig.suptitle(title or (f"Exit temperature per piece (red: required {spec.required_low:.0f}-{spec.required_high:.0f} C, "
                           f"blue: desired {spec.desired_low:.0f}-{spec.desired_high:.0f} C)"), fontsize=11)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def plot_finetune_curve(csv_path: Path, out_png: Path):
    """The gradient fine-tuning's objective and desired-window fraction (of each step's batch of training
    episodes) against the step, one line per seed; returns the path, or None with no rows."""
    plt = _pyplot()
    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), layout="constrained")
    for s in sorted({int(r["seed"]) for r in rows}):
        rs = [r for r in rows if int(r["seed"]) == s]
        x = np.array([int(r["step"]) for r in rs])
        axes[0].plot(x, [float(r["loss"]) for r in rs], lw=0.8, label=f"seed {s}")
        axes[1].plot(x, [100 * float(r["desired"]) for r in rs], lw=0.8, label=f"seed {s}")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("process objective (log scale)")
    axes[0].set_title("mean ((T_exit - 1070 C) / 5 K)^2 + overheat term", fontsize=9)
    axes[1].set_ylabel("pieces in 1060-1080 C (%)")
    axes[1].set_title("each step's batch of training episodes; dashed: the 95 % target", fontsize=9)
    axes[1].axhline(95.0, color="tab:blue", ls="--", lw=1)
    for ax in axes:
        ax.set_xlabel("fine-tuning step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Gradient fine-tuning through the twin (training episodes)")
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png
