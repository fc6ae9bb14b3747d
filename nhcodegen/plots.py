"""Figures: closed-loop trajectories in the arrangement of the paper's Fig. 3."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

FORMATS = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps")  # matplotlib writes these without extras


def plot_closed_loops(results: Sequence, path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problem = results[0].problem
    rows = problem.nx + problem.nu + 1
    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.6 * rows), sharex=True)
    for r in results:
        label = f"{r.controller} ({r.backend})"
        t = np.arange(len(r.states)) * problem.ts
        for i, name in enumerate(problem.state_names):
            line, = axes[i].plot(t, r.states[:, i], label=label)
            if not r.feasible:
                axes[i].plot(t[-1], r.states[-1, i], "*", color=line.get_color(), markersize=12)
        tu = np.arange(len(r.inputs)) * problem.ts
        for j, name in enumerate(problem.input_names):
            axes[problem.nx + j].step(tu, r.inputs[:, j], where="post", label=label)
        ts = np.arange(len(r.solve_time)) * problem.ts
        axes[-1].plot(ts, r.solve_time * 1e3, label=label)
    unit = lambda units, i: f" [{units[i]}]" if units and units[i] else ""  # noqa: E731
    # with run-time parameters the reference moves with them: drawn as it was in force
    moving = getattr(results[0], "parameters", None) is not None
    x_refs = results[0].references()[0] if moving else None
    t_ref = np.arange(len(results[0].states)) * problem.ts
    for i, name in enumerate(problem.state_names):
        axes[i].set_ylabel(name + unit(problem.state_units, i))
        if moving and np.ptp(x_refs[:, i]) > 0:
            axes[i].step(t_ref, x_refs[:, i], where="post", color="grey", linestyle="--", linewidth=0.8, label="reference")
        elif problem.x_ref[i]:
            axes[i].axhline(problem.x_ref[i], color="grey", linestyle="--", linewidth=0.8)
    for j, name in enumerate(problem.input_names):
        ax = axes[problem.nx + j]
        ax.set_ylabel(name + unit(problem.input_units, j))
        for b in (problem.u_lb[j], problem.u_ub[j]):
            ax.axhline(b, color="grey", linestyle=":", linewidth=0.8)
        if problem.u_ref[j]:
            ax.axhline(problem.u_ref[j], color="grey", linestyle="--", linewidth=0.8)
    axes[-1].set_ylabel("solve [ms]")
    axes[-1].set_yscale("log")
    axes[-1].set_xlabel("time [s]")
    axes[0].legend(loc="upper right", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
