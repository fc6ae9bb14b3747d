"""The report's discussion: plain-words findings, generated from the numbers."""

from __future__ import annotations

from typing import Sequence

from ..simulate import STABILISED_TOL
from .study import PAPER, UPRIGHT_TOL
from .tables import fmt


def _compare_range(ours: tuple[float, float], paper: Sequence[float]) -> str:
    a, b = ours
    c, d = paper
    if c - 0.005 <= a and b <= d + 0.005:
        return "within the paper's range"
    if b < c:
        return "below the paper's range"
    if a > d:
        return "above the paper's range"
    return "overlapping the paper's range but not inside it"


def discussion(rep: dict) -> list[str]:
    """Plain-words findings, generated from the numbers (never edited toward the paper)."""
    out: list[str] = []
    s = rep["settings"]
    if s["quick"]:
        out.append(f"This is a --quick run ({s['samples']} + {s['val']} samples, {s['seeds']} seeds keeping {s['keep']}, "
                   f"{s['epochs']} epochs, horizon sweep at N = {', '.join(map(str, s['sweep']))}). Its networks are trained "
                   "on a fraction of the paper's data for a fraction of its epochs, so every network-based figure below is "
                   "expected to differ from the paper; only the baseline and short-horizon rows are comparable.")
    t3 = {(r["controller"], r["backend"]): r for r in rep["tables"].get("table3", [])}
    P = PAPER["table3"]

    def rows_py(c):
        return t3.get((c, "python"))

    b = rows_py("baseline")
    if b:
        pj = P["baseline"]["J"][0]
        agree = abs(b["J_min"] - pj) <= 0.005 + 1e-4 * pj
        out.append(f"Baseline (N = {s['horizon'] + s['tail']}): J = {b['J_min']:.4f} against the paper's {pj}; "
                   + ("agrees to the paper's two decimals." if agree else f"differs by {b['J_min'] - pj:+.3f}.")
                   + (" It is feasible over all steps." if b["feasible"] == b["networks"] else " It becomes INFEASIBLE, unlike in the paper."))
    sh = rows_py("short")
    if sh:
        if sh["feasible"] == sh["networks"]:
            out.append("Short horizon: stays feasible, unlike the paper (which reports infeasibility at step 69).")
        else:
            step = sh["failure_steps"][0]
            same = step == PAPER["short_failure_step"]
            out.append(f"Short horizon (M = {s['horizon']}): infeasible at step {step} (t = {step * rep['problem']['ts']:.2f} s), "
                       f"J = {sh['J_min']:.4f}; the paper: step 69 (1.38 s), J = 203.67 — "
                       + ("the same step" if same else "a different step") + ".")
    nh = rows_py("nh")
    if nh:
        rng = (nh["J_min"], nh["J_max"])
        out.append(f"Neural Horizon MPC ({nh['networks']} networks): J in [{rng[0]:.2f}, {rng[1]:.2f}], "
                   f"{_compare_range(rng, P['nh']['J'])} [103.51, 107.22]; feasible for {nh['feasible']} of {nh['networks']}, "
                   f"stabilised (‖x_T‖∞ < {STABILISED_TOL}) for {nh['stabilised']}; input and state bounds respected by "
                   f"{nh['bounds_respected']} of {nh['networks']}.")
    nb = rows_py("nh-nobounds")
    if nb and nh:
        diff = rep["checks"].get("nh_vs_nobounds_max_state_diff")
        same = diff is not None and diff < 1e-6 and bool(rep["checks"].get("nh_vs_nobounds_same_length"))
        out.append(f"Without tail state bounds: J in [{nb['J_min']:.2f}, {nb['J_max']:.2f}]; largest state difference to the "
                   f"bounded version with the same network {fmt(diff)} — "
                   + ("identical trajectories, as the paper reports." if same else "NOT identical, unlike the paper's report."))
    co = rows_py("cost")
    if co:
        tr = next((r for r in rep["tables"].get("table2", []) if r["kind"] == "cost"), None)
        seeds_txt = (f"; over all {tr['seeds']} trained seeds (training closed loops) {tr['seeds'] - tr['seeds_feasible']} become "
                     f"infeasible (paper: 6 of 10)") if tr else ""
        out.append(f"Cost-Estimation MPC: of the {co['networks']} kept networks {co['networks'] - co['feasible']} become infeasible "
                   f"and {co['stabilised']} stabilise; J in [{co['J_min']:.2f}, {co['J_max']:.2f}] against the paper's "
                   f"[385.11, 1801.98]{seeds_txt}. (J of an infeasible run sums only the steps before the failure.)")
    im = rows_py("imitation")
    if im:
        rng = (im["J_min"], im["J_max"])
        out.append(f"Imitation controller: J in [{rng[0]:.2f}, {rng[1]:.2f}] ({_compare_range(rng, P['imitation']['J'])} "
                   f"[104.39, 106.08]); {im['input_violating']} of {im['networks']} violate the input bounds "
                   f"(largest violation {fmt(im['max_input_violation'])} N; the paper: most do), {im['state_violating']} the "
                   f"state bounds; {im['feasible']} of {im['networks']} run all steps, {im['stabilised']} stabilise.")
    if b and nh:
        ours = b["time_ms"]["mean"] / nh["time_ms"]["mean"]
        paper = P["baseline"]["ms_mean"] / P["nh"]["ms_mean"]
        out.append(f"Wall time (pure Python, as in the paper): baseline {b['time_ms']['mean']:.2f} ms, nh {nh['time_ms']['mean']:.2f} ms "
                   f"per step on average, a ratio of {ours:.2f} (paper {paper:.2f}: 160 / 53 ms on a Ryzen 9 5950X). Absolute "
                   "times are this machine's and are not comparable with the paper's.")
        frac = rep["checks"].get("nh_faster_than_baseline_fraction")
        if frac is not None:
            out.append(f"The paper says nh is faster than the baseline at every iteration: here at {frac:.1%} of the time steps "
                       "(same step index, Python backend, repeat 0).")
    if sh and nh:
        faster = nh["time_ms"]["mean"] < sh["time_ms"]["mean"]
        out.append(f"nh against the short horizon: {nh['time_ms']['mean']:.2f} vs {sh['time_ms']['mean']:.2f} ms on average — nh is "
                   + ("faster, as in the paper." if faster else "slower, unlike the paper (53 vs 63 ms)."))
    if nb and nh:
        faster = nb["time_ms"]["mean"] < nh["time_ms"]["mean"]
        out.append(f"nh without tail bounds: {nb['time_ms']['mean']:.2f} ms vs {nh['time_ms']['mean']:.2f} ms with — "
                   + ("faster, as in the paper (49 vs 53 ms)." if faster else "not faster, unlike the paper (49 vs 53 ms)."))
    if im:
        out.append(f"Imitation network evaluation: {im['time_ms']['mean']:.3f} ms per step (paper 0.09 ms).")
    for r in rep["tables"].get("backends", []):
        out.append(f"{r['label']}: the generated C controller is {r['ratio_median_per_step']:.2f}x faster than the pure-Python one "
                   f"(median of per-step ratios; {r['ratio_of_means']:.2f}x on the means), same feasibility: "
                   f"{'yes' if r['same_feasibility'] else 'NO'}, J relative difference at most {fmt(r['J_max_rel_diff'])}.")
    for r in rep["tables"].get("table2", []):
        rng = (r["r2_val_min"], r["r2_val_max"])
        out.append(f"R^2 of the {r['kind']} network (kept {len(r['kept_seeds'])}): [{rng[0]:.4f}, {rng[1]:.4f}], "
                   f"{_compare_range(rng, r['paper_r2'])} [{r['paper_r2'][0]}, {r['paper_r2'][1]}].")
        if r["kind"] == "state":
            out.append(f"Assumption 1 (‖f_s − Phi_gamma‖∞ < gamma = {r['a1_gamma']}) holds on the validation split for "
                       f"{r['a1_holds']} of {len(r['kept_seeds'])} kept state networks: the largest error is "
                       f"{fmt(r['a1_max_err_min'])} to {fmt(r['a1_max_err_max'])}, and only {r['a1_within_min']:.1%} to "
                       f"{r['a1_within_max']:.1%} of the samples are within gamma. The paper assumes it and reports no measurement "
                       "of it; its recursive-feasibility argument (Corollary 1) therefore does not cover these networks as "
                       "trained, although their closed loops can still be feasible.")
    sw = rep["tables"].get("sweep", [])
    if sw:
        stab = [r["horizon"] for r in sw if r["stabilised"]]
        up = [r["horizon"] for r in sw if r["upright"]]
        smallest = None
        ns = sorted(r["horizon"] for r in sw)
        for n in ns:
            if all(r["stabilised"] for r in sw if r["horizon"] >= n):
                smallest = n
                break
        txt = (f"Horizon sweep (Fig. 2, N = {ns[0]}..{ns[-1]}, {len(ns)} points): stabilised (feasible and ‖x_T‖∞ < "
               f"{STABILISED_TOL}) for N in {{{', '.join(map(str, stab))}}}; ")
        txt += (f"from N = {smallest} on every tested horizon stabilises" if smallest is not None else "no horizon stabilises")
        txt += f" (paper: below {PAPER['min_stabilising_horizon']} the MPC fails to stabilise). "
        txt += f"With the pole alone upright at 5 s (|theta_T|, |omega_T| < {UPRIGHT_TOL}): N in {{{', '.join(map(str, up))}}}."
        if smallest is not None and smallest != PAPER["min_stabilising_horizon"]:
            txt += f" Our threshold differs from the paper's by {smallest - PAPER['min_stabilising_horizon']:+d}."
        infeasible = [r["horizon"] for r in sw if not r["feasible"]]
        if infeasible:
            txt += f" Infeasible: N in {{{', '.join(map(str, infeasible))}}}."
        out.append(txt)
    return out
