"""The report's figures: Figs. 2-4 of the paper, per-step solve times and Assumption 1."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .study import CONTROLLER_ROWS, PAPER, Study
from .tables import pooled_ms


def figures(study: Study, rep: dict) -> list[str]:
    from ..plots import plot_closed_loops

    out_dir, files = study.out, []
    tag = " (quick)" if study.s.quick else ""
    if study.closed:
        first_py = lambda t, r: r["backend"] == "python" and r["repeat"] == 0  # noqa: E731
        fig3 = closed_loop_objects(study, lambda t, r: first_py(t, r) and t["controller"] in ("short", "baseline", "nh"))
        fig3.sort(key=lambda c: ("short", "baseline", "nh").index(c.controller.split(" ")[0]))
        if fig3:
            plot_closed_loops(fig3, out_dir / "fig3_short_baseline_nh.png",
                              f"Fig. 3{tag}: short horizon, baseline, neural horizon (Python); * = infeasible")
            files.append("fig3_short_baseline_nh.png")
        approx = ("cost", "nh", "nh-nobounds", "imitation")
        fig4 = closed_loop_objects(study, lambda t, r: first_py(t, r) and t["controller"] in approx)
        fig4.sort(key=lambda c: approx.index(c.controller.split(" ")[0]))
        if fig4:
            plot_closed_loops(fig4, out_dir / "fig4_approximation_based.png",
                              f"Fig. 4{tag}: all approximation-based controllers (Python); * = infeasible")
            files.append("fig4_approximation_based.png")
        figure_times(rep["closed_loops"], out_dir / "fig_solve_times.png")
        files.append("fig_solve_times.png")
    if study.sweep:
        figure_sweep(rep["tables"]["sweep"], out_dir / "fig2_horizon_sweep.png",
                     f"Fig. 2{tag}: baseline trajectory cost against horizon N (Python)")
        files.append("fig2_horizon_sweep.png")
    if "state" in study.training and study.data is not None:
        from ..dataset import load_dataset
        from ..network import load_network
        from ..train import features_labels

        data = load_dataset(study.data["path"])
        xv, yv = features_labels(study.problem, data, "state", "val")
        errors = {}
        for k in study.training["state"]["kept"]:
            net = load_network(k["file"], kind="state")
            errors[k["seed"]] = np.abs(net(xv) - yv).max(axis=1)
        figure_assumption1(errors, study.s.gamma, out_dir / "fig_assumption1.png")
        files.append("fig_assumption1.png")
    return files


def closed_loop_objects(study: Study, selector: Callable[[dict, dict], bool]):
    from ..simulate import ClosedLoop

    out = []
    for task in study.closed:
        for run in task["runs"]:
            if not selector(task, run):
                continue
            net = task["network"]
            name = task["controller"] + ("" if net is None else f" s{net['seed']}")
            out.append(ClosedLoop(study.problem, name, run["backend"], study.s.steps, np.asarray(run["states"]),
                                  np.asarray(run["inputs"]).reshape(-1, study.problem.nu), np.asarray(run["solve_time"]),
                                  np.asarray(run["iterations"], dtype=int), run["statuses"], run["first_failure_step"]))
    return out


def figure_sweep(rows: Sequence[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    n = np.array([r["horizon"] for r in rows])
    J = np.array([r["cost"] for r in rows])
    ax.plot(n, J, "-", color="grey", linewidth=0.8)
    groups = (("stabilised", lambda r: r["stabilised"], "o", "tab:green"),
              ("feasible, not stabilised at 5 s", lambda r: r["feasible"] and not r["stabilised"], "s", "tab:orange"),
              ("infeasible (J up to the failure)", lambda r: not r["feasible"], "x", "tab:red"))
    for label, pick, marker, color in groups:
        idx = [i for i, r in enumerate(rows) if pick(r)]
        if idx:
            ax.plot(n[idx], J[idx], marker, color=color, label=label, markersize=7, linestyle="none")
    ax.axvline(PAPER["min_stabilising_horizon"] - 0.5, color="tab:blue", linestyle=":", linewidth=1,
               label=f"paper: fails below N = {PAPER['min_stabilising_horizon']}")
    ax.set_yscale("log")
    ax.set_xlabel("baseline horizon N")
    ax.set_ylabel("trajectory cost J (5 s)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_assumption1(errors: dict[int, np.ndarray], gamma: float, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    hi = max(float(e.max()) for e in errors.values())
    bins = np.logspace(np.log10(max(1e-4, min(float(e.min()) for e in errors.values()))), np.log10(max(hi, gamma * 1.1)), 60)
    for seed, e in errors.items():
        ax.hist(e, bins=bins, histtype="step", label=f"seed {seed}: max {e.max():.3g}, {np.mean(e < gamma):.1%} < gamma")
    ax.axvline(gamma, color="black", linestyle="--", label=f"gamma = {gamma}")
    ax.set_xscale("log")
    ax.set_xlabel("infinity-norm error of f_s(x_M) against the tail of Phi_gamma(x), per validation sample")
    ax.set_ylabel("samples")
    ax.set_title("Assumption 1: state-network error against gamma (validation split)")
    ax.legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_times(runs: Sequence[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, data = [], []
    for ctrl, _, label in CONTROLLER_ROWS:
        for backend in ("python", "c"):
            ms = pooled_ms(r for r in runs if r["controller"] == ctrl and r["backend"] == backend)
            if ms.size:
                labels.append(f"{label}\n({backend})")
                data.append(ms)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize="x-small", rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("solve time per step [ms]")
    ax.set_title("Per-step wall time of every closed loop of Table III")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
