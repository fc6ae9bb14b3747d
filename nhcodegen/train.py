"""Training the tail networks with PyTorch (CPU), and choosing seeds by closed loop.

* state:     x_M -> x_{M+1..N} (nx * tail outputs, stage-major)
* cost:      x_M -> [sum_{k=M+1}^{N} x_k'Q x_k (x_N with P), sum_{k=M}^{N-1} u_k'R u_k],
             x and u as deviations from the problem's reference (x_ref, u_ref)
* imitation: x_0 -> u_0

With run-time parameters p (drawn over their box by datagen) the state and cost networks
take (x_M, p): the tail depends on the setpoint or the model parameter.

Inputs and outputs are standardised inside the model (saved with it), the loss is MSE
on standardised labels, the optimiser Adam. Seeds train in parallel processes with
one torch thread each: a 3 x 32 MLP is far too small for intra-op threading to pay,
so two processes on two cores beat one process with two threads.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import variants
from .dataset import Dataset, load_dataset
from .errors import NhError
from .files import ensure_writable_dir, write_text_atomic
from .parallel import open_runner, progress_bar
from .network import MLP, with_heads
from .problem import Problem, as_problem, check_same_problem

from .variants import RANKED_BY as KIND_CONTROLLER  # the controller whose closed loop ranks each kind

# several heads: the weight of every head's error beside the nearest and the cheapest head's, and
# the spread of the draw that sets a fine-tune's copies of its network apart
HEADS_SPREAD = 0.02
HEADS_INIT_SPREAD = 0.05


@dataclasses.dataclass(frozen=True)
class TrainSpec:
    kind: str
    epochs: int = 2500
    hidden: tuple[int, ...] = (32, 32, 32)
    batch_size: int = 512
    lr: float = 3e-3
    lr_final: float = 1e-5
    weight_decay: float = 0.0
    # shift a state network's output so that the regulated point maps exactly onto its own
    # tail (anchor_at_reference): the closed loop's rest is then a fixed point of the shift
    anchor: bool = False
    # state networks: weight of a penalty on a predicted tail cost below the label's (relative,
    # squared). The controller's optimiser moves x_M to where the predicted tail is cheap, so an
    # optimistic error is the one it finds and follows (docs/robustness.md); 0 is the paper's MSE.
    optimism_weight: float = 0.0
    # start from this network file's weights and standardisation instead of a random draw (its
    # layer widths replace ``hidden``): a fine-tune, which keeps what the closed loop of the
    # network it starts from does well where a new draw of the seed lottery would not
    init: str | None = None
    # loss weight of the samples labelled on closed loops (scripts/dagger.py adds them, with a
    # negative chain id) against 1 for datagen's: where the controller actually goes
    closed_loop_weight: float = 1.0
    # with ``init``: weight of a term that keeps the network's outputs at the init's own on every
    # training sample (its squared difference, standardised) beside the labels' error. The labels
    # then move the network only where they disagree with it strongly enough; elsewhere its
    # closed loop, and the solvers' behaviour along it, stay the init's (docs/robustness.md)
    hold_init: float = 0.0
    # state networks: candidate tails side by side, each from its own hidden layers, trained so
    # that each sample's nearest head fits it (heads specialise, e.g. one per swing direction)
    # and the head of least tail cost, the one the controller's soft minimum picks, fits it too.
    # A network of one head cannot follow a tail that jumps with x_M; it averages the branches.
    heads: int = 1

    def check(self) -> None:
        if self.kind not in KIND_CONTROLLER:
            raise NhError(f"kind {self.kind}: choose one of {', '.join(KIND_CONTROLLER)}", args_named=("kind",))
        if self.epochs < 1:
            raise NhError(f"epochs {self.epochs}: must be at least 1", args_named=("epochs",))
        if not self.hidden or min(self.hidden) < 1:
            raise NhError(f"hidden {self.hidden}: need at least one layer of at least one unit", args_named=("hidden",))
        if self.batch_size < 1 or not (self.lr > 0):
            raise NhError("batch_size and lr must be positive", args_named=("batch_size", "lr"))
        if self.anchor and self.kind != "state":
            raise NhError(f"anchor: only for state networks (kind {self.kind}); train without --anchor", args_named=("anchor",))
        if not (self.optimism_weight >= 0 and np.isfinite(self.optimism_weight)):
            raise NhError(f"optimism weight {self.optimism_weight}: must be a finite number >= 0", args_named=("optimism_weight",))
        if self.optimism_weight and self.kind != "state":
            raise NhError(f"optimism weight: only for state networks (kind {self.kind}); train without --optimism-weight",
                          args_named=("optimism_weight",))
        if not (self.closed_loop_weight > 0 and np.isfinite(self.closed_loop_weight)):
            raise NhError(f"closed-loop weight {self.closed_loop_weight}: must be a finite number > 0",
                          args_named=("closed_loop_weight",))
        if not (self.hold_init >= 0 and np.isfinite(self.hold_init)):
            raise NhError(f"hold init {self.hold_init}: must be a finite number >= 0", args_named=("hold_init",))
        if isinstance(self.heads, bool) or not isinstance(self.heads, int) or self.heads < 1:
            raise NhError(f"heads {self.heads}: must be a positive integer", args_named=("heads",))
        if self.heads > 1 and (self.kind != "state" or self.anchor or self.optimism_weight or self.hold_init):
            raise NhError(f"heads {self.heads}: only for state networks, without --anchor, --optimism-weight and --hold-init; "
                          "train with --heads 1 or drop those", args_named=("heads",))
        if self.hold_init and self.init is None:
            raise NhError("hold init: needs a network to hold to; pass --init NET or drop --hold-init",
                          args_named=("hold_init",))


def features_labels(problem: Problem, data: Dataset, kind: str, split: str) -> tuple[np.ndarray, np.ndarray]:
    X, U = data.split(split)
    x_M, tail, tail_inputs, P = data.tails(split)  # the off-path samples too
    if problem.n_p and P is None:
        raise NhError(f"data set: has no parameters, problem {problem.name!r} has {', '.join(problem.parameters)}; regenerate it")
    if problem.n_p:
        x_M = np.hstack([x_M, P])
    if kind == "state":
        return x_M, tail.reshape(len(tail), -1)
    if kind == "cost":
        x_ref, u_ref = (r[:, None, :] for r in sample_references(problem, P, len(tail)))
        tail = tail - x_ref
        state_cost = np.einsum("ski,ij,skj->s", tail[:, :-1], problem.Q, tail[:, :-1])
        state_cost += np.einsum("si,ij,sj->s", tail[:, -1], problem.P, tail[:, -1])
        du = tail_inputs - u_ref
        input_cost = np.einsum("ski,ij,skj->s", du, problem.R, du)
        return x_M, np.stack([state_cost, input_cost], axis=1)
    if problem.n_p:
        raise NhError(f"kind imitation: not available for a problem with parameters ({', '.join(problem.parameters)}); "
                      "train a state or cost network", args_named=("kind",))
    return X[:, 0], U[:, 0]


def sample_references(problem: Problem, P: np.ndarray | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(x_ref, u_ref) of each of n samples: at its own parameters P, or the problem's constant ones."""
    if problem.n_p:
        refs = [problem.reference_at(p) for p in P]
        return np.array([r[0] for r in refs]), np.array([r[1] for r in refs])
    return np.tile(problem.x_ref, (n, 1)), np.tile(problem.u_ref, (n, 1))


def tail_cost_terms(problem: Problem, data: Dataset, split: str) -> tuple[np.ndarray, np.ndarray]:
    """What the controller's tail cost needs of a state label: each sample's reference state
    and the per-stage weights (Q, P last), so that cost(y) = sum_j (y_j - ref)' W_j (y_j - ref)
    is the objective's term of a tail y."""
    _, tail, _, P = data.tails(split)
    weights = np.stack([problem.Q] * (tail.shape[1] - 1) + [problem.P])
    return sample_references(problem, P, len(tail))[0], weights


def check_anchor(problem: Problem) -> None:
    if problem.n_p:
        raise NhError(f"anchor: problem {problem.name!r} has run-time parameters ({', '.join(problem.parameters)}), "
                      "its regulated point moves with them; train without --anchor", args_named=("anchor",))


def anchor_at_reference(net: MLP, problem: Problem) -> float:
    """Shift a state network's output (its out_mean) so that x_M = x_ref maps exactly onto the tail
    x_ref, ..., x_ref; returns the largest shift. Without it the network's error there (a few 1e-3
    on the torque pendulum) makes the NLP's solution at rest a plan that drifts away from x_ref: each
    shifted warm start is off by a stage and every solve at rest takes a Newton step more than the
    baseline's (docs/performance.md, section 6). A problem with run-time parameters moves x_ref with
    them, which one constant shift cannot follow: refused."""
    check_anchor(problem)
    x_ref = np.asarray(problem.x_ref, dtype=float)
    if net.n_in != x_ref.size or net.n_out % x_ref.size:
        raise NhError(f"anchor: the network maps {net.n_in} inputs to {net.n_out} outputs, not x_M to a state tail",
                      args_named=("anchor",))
    error = net(x_ref) - np.tile(x_ref, net.n_out // x_ref.size)
    net.out_mean = net.out_mean - error
    return float(np.abs(error).max())


def r2_score(y: np.ndarray, y_hat: np.ndarray) -> float:
    """Mean over outputs of 1 - SS_res / SS_tot (outputs with no variance are skipped)."""
    ss_tot = ((y - y.mean(axis=0)) ** 2).sum(axis=0)
    ss_res = ((y - y_hat) ** 2).sum(axis=0)
    keep = ss_tot > 1e-12 * max(1.0, float(ss_tot.max()))
    return float(np.mean(1.0 - ss_res[keep] / ss_tot[keep]))


def _standardiser(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean, std = a.mean(axis=0), a.std(axis=0)
    return mean, np.where(std > 1e-8, std, 1.0)


def closed_loop_sample_weights(data: Dataset, kind: str, split: str, weight: float) -> np.ndarray | None:
    """Per sample of features_labels(split): ``weight`` for the samples labelled on closed loops
    (chain id < 0: scripts/dagger.py), 1 for the others, scaled to a mean of 1; None at weight 1."""
    if weight == 1.0:
        return None
    chain = data.arrays.get(f"{split}_chain")
    closed = (chain < 0) if chain is not None else np.zeros(len(data.split(split)[0]), dtype=bool)
    if kind != "imitation":  # the off-path samples follow the chains' (Dataset.tails), none from a closed loop
        closed = np.concatenate([closed, np.zeros(len(data.tails(split)[0]) - len(closed), dtype=bool)])
    if not closed.any():
        raise NhError(f"closed-loop weight {weight}: the data set has no samples labelled on closed loops "
                      "(scripts/dagger.py adds them); train without --closed-loop-weight", args_named=("closed_loop_weight",))
    w = np.where(closed, weight, 1.0)
    return w / w.mean()


def initial_network(spec: TrainSpec, problem: Problem, n_in: int, n_out: int) -> MLP | None:
    """The network a fine-tune starts from (spec.init), checked against the data it is to fit."""
    if spec.init is None:
        return None
    from .network import load_network

    net = load_network(spec.init)
    if net.heads > 1:
        raise NhError(f"init {spec.init}: has {net.heads} heads; fine-tune a one-head network (--heads K starts K heads from it)",
                      args_named=("init",))
    if net.kind != spec.kind:
        raise NhError(f"init {spec.init}: is a {net.kind!r} network, training makes a {spec.kind!r} one; "
                      f"pass a {spec.kind} network or --kind {net.kind}", args_named=("init",))
    digest = net.metadata.get("problem_digest")
    if digest is not None and digest != problem.digest():
        raise NhError(f"init {spec.init}: was trained for another problem than the data set's "
                      f"({net.metadata.get('problem')!r}); pass a network of problem {problem.name!r}", args_named=("init",))
    if (net.n_in, net.n_out) != (n_in, n_out):
        raise NhError(f"init {spec.init}: maps {net.n_in} -> {net.n_out}, the data set's samples are {n_in} -> {n_out} "
                      "(other horizons?); pass a network of the data set's horizons", args_named=("init",))
    return net


def fit(features: np.ndarray, labels: np.ndarray, spec: TrainSpec, seed: int, progress=None,
        tail_cost: tuple[np.ndarray, np.ndarray] | None = None, sample_weight: np.ndarray | None = None,
        init: MLP | None = None) -> MLP:
    """Train one MLP; ``progress(epoch, loss)`` is called every few epochs. ``tail_cost``
    (tail_cost_terms) is needed with spec.optimism_weight; ``sample_weight`` (mean 1) weighs
    each sample's squared error; ``init`` (initial_network) is the network to start from
    (its standardisation is kept)."""
    try:
        import torch
    except ImportError:
        raise NhError("training needs PyTorch, which is not installed: pip install 'nhcodegen[train]' "
                      "(the project's set-up pins the CPU build: pip install torch==2.13.0)") from None

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    if init is not None:
        in_mean, in_std, out_mean, out_std = init.in_mean, init.in_std, init.out_mean, init.out_std
    else:
        in_mean, in_std = _standardiser(features)
        out_mean, out_std = _standardiser(labels)
    xs = torch.as_tensor((features - in_mean) / in_std, dtype=torch.float32)
    ys = torch.as_tensor((labels - out_mean) / out_std, dtype=torch.float32)
    def trunk() -> Any:
        layers: list[Any] = []
        width = xs.shape[1]
        for h in spec.hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.Tanh()]
            width = h
        layers.append(torch.nn.Linear(width, ys.shape[1]))
        return torch.nn.Sequential(*layers)

    heads = [trunk() for _ in range(spec.heads)]
    if init is not None:
        with torch.no_grad():
            for k, head in enumerate(heads):
                for linear, W, b in zip((m for m in head if isinstance(m, torch.nn.Linear)), init.weights, init.biases):
                    linear.weight.copy_(torch.as_tensor(W))
                    linear.bias.copy_(torch.as_tensor(b))
                    if k:  # copies of one network get the same gradients: a small draw sets them apart
                        linear.weight.add_(HEADS_INIT_SPREAD * torch.randn(linear.weight.shape, generator=gen))
                        linear.bias.add_(HEADS_INIT_SPREAD * torch.randn(linear.bias.shape, generator=gen))
    model = heads[0] if spec.heads == 1 else torch.nn.ModuleList(heads)
    weights_t = None if sample_weight is None else torch.as_tensor(sample_weight, dtype=torch.float32)
    # the init's own outputs, standardised as the labels are: what spec.hold_init holds to
    if spec.hold_init and init is None:
        raise NhError("hold init: needs the network to hold to; pass init (initial_network) or hold_init 0",
                      args_named=("hold_init",))
    held = torch.as_tensor((init(features) - out_mean) / out_std, dtype=torch.float32) if spec.hold_init else None
    # fused: one kernel per step instead of a dozen foreach ops; the same Adam, ~25 % less
    # time per step for these small networks (the per-op overhead dominates)
    opt = torch.optim.Adam(model.parameters(), lr=spec.lr, weight_decay=spec.weight_decay, fused=True)
    # cosine decay from lr to lr_final: late epochs refine instead of jittering
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=spec.epochs, eta_min=spec.lr_final)
    n = xs.shape[0]
    loss_fn = torch.nn.MSELoss()
    optimism = cost = None
    if spec.optimism_weight or spec.heads > 1:
        if tail_cost is None:
            raise NhError("optimism weight and heads: fit needs the tail cost's terms (tail_cost_terms)", args_named=("tail_cost",))
        refs, weights = tail_cost
        stages = weights.shape[0]
        w = torch.as_tensor(weights, dtype=torch.float32)
        mean_t, std_t = (torch.as_tensor(a, dtype=torch.float32) for a in (out_mean, out_std))
        refs_t = torch.as_tensor(refs, dtype=torch.float32)[:, None, :]

        def cost(y_std, idx):  # the tail cost of standardised outputs
            d = (y_std * std_t + mean_t).reshape(len(idx), stages, -1) - refs_t[idx]
            return torch.einsum("bsi,sij,bsj->b", d, w, d)

    if spec.optimism_weight:
        all_idx = torch.arange(n)
        cost_true = cost(ys, all_idx)
        # relative to the label's cost, floored at the median so that near-zero tails do not dominate
        cost_scale = cost_true + cost_true.median()

        def optimism(pred, idx):
            return spec.optimism_weight * torch.mean((torch.relu(cost_true[idx] - cost(pred, idx)) / cost_scale[idx]) ** 2)

    def heads_error(x, y, idx):
        """Each sample's squared error: the nearest head's, plus the cheapest head's (the one the
        controller takes), plus a little of every head's so that none drifts off the data."""
        preds = [head(x) for head in heads]
        se = torch.stack([torch.mean((p - y) ** 2, dim=1) for p in preds], dim=1)
        with torch.no_grad():
            chosen = torch.stack([cost(p, idx) for p in preds], dim=1).argmin(dim=1)
        return se.min(dim=1).values + se.gather(1, chosen[:, None])[:, 0] + HEADS_SPREAD * se.mean(dim=1)

    for epoch in range(spec.epochs):
        perm = torch.randperm(n, generator=gen)
        total = torch.zeros(())  # summed as a tensor: no synchronising .item() per step
        for start in range(0, n, spec.batch_size):
            idx = perm[start:start + spec.batch_size]
            opt.zero_grad(set_to_none=True)
            if spec.heads > 1:
                per_sample = heads_error(xs[idx], ys[idx], idx)
                loss = torch.mean(per_sample if weights_t is None else weights_t[idx] * per_sample)
            else:
                pred = model(xs[idx])
                loss = (loss_fn(pred, ys[idx]) if weights_t is None
                        else torch.mean(weights_t[idx] * torch.mean((pred - ys[idx]) ** 2, dim=1)))
            if optimism is not None:
                loss = loss + optimism(pred, idx)
            if held is not None:
                loss = loss + spec.hold_init * loss_fn(pred, held[idx])
            loss.backward()
            opt.step()
            total += loss.detach() * len(idx)
        sched.step()
        if progress is not None and (epoch % 10 == 9 or epoch == spec.epochs - 1):
            progress(epoch + 1, float(total) / n)
    nets = []
    for head in heads:
        linears = [m for m in head if isinstance(m, torch.nn.Linear)]
        nets.append(MLP([m.weight.detach().double().numpy().copy() for m in linears],
                        [m.bias.detach().double().numpy().copy() for m in linears],
                        in_mean, in_std, out_mean, out_std, {"kind": spec.kind, "activation": "tanh"}))
    return nets[0] if spec.heads == 1 else with_heads(nets, nets[0].metadata)


def predict(net: MLP, problem: Problem, data: Dataset, split: str, x: np.ndarray) -> np.ndarray:
    """The network's tail at each sample of ``split``: of several heads, the one whose tail cost
    (Q, P, as training picks it) is lowest."""
    pred = net(x)
    if net.heads == 1:
        return pred
    refs, weights = tail_cost_terms(problem, data, split)
    out = pred.reshape(len(x), net.heads, weights.shape[0], -1)
    d = out - refs[:, None, None, :]
    chosen = np.einsum("bksi,sij,bksj->bk", d, weights, d).argmin(axis=1)
    return out[np.arange(len(x)), chosen].reshape(len(x), -1)


def evaluate(net: MLP, problem: Problem, data: Dataset, kind: str, gamma: float) -> dict[str, Any]:
    xv, yv = features_labels(problem, data, kind, "val")
    pred = predict(net, problem, data, "val", xv)
    metrics: dict[str, Any] = {"r2_val": r2_score(yv, pred), "mse_val": float(np.mean((yv - pred) ** 2))}
    xt, yt = features_labels(problem, data, kind, "train")
    metrics["r2_train"] = r2_score(yt, predict(net, problem, data, "train", xt))
    n_chains = len(data.split("val")[0])
    offpath = len(yv) - n_chains if kind != "imitation" else 0  # tails() puts the off-path samples last
    if offpath:
        metrics["val_offpath_samples"] = offpath
        metrics["r2_val_chains"] = r2_score(yv[:n_chains], pred[:n_chains])
    if kind == "state":
        err = np.abs(pred - yv).max(axis=1)  # infinity norm per sample
        metrics.update(assumption1_max_inf_error=float(err.max()), assumption1_gamma=gamma,
                       assumption1_fraction_within_gamma=float(np.mean(err < gamma)),
                       assumption1_holds_on_val=bool(err.max() < gamma))
        if offpath:  # the chains alone: comparable with a data set made without off-path samples
            metrics.update(assumption1_max_inf_error_chains=float(err[:n_chains].max()),
                           assumption1_fraction_within_gamma_chains=float(np.mean(err[:n_chains] < gamma)))
    if problem.n_p:  # over the parameter box: the same figures per quarter of each parameter's range
        # the features end with each sample's parameters, off-path samples included
        metrics["over_parameters"] = parameter_box_metrics(problem, xv[:, -problem.n_p:], yv, pred, kind, gamma)
    return metrics


def parameter_box_metrics(problem: Problem, P: np.ndarray, y: np.ndarray, pred: np.ndarray, kind: str,
                          gamma: float, bins: int = 4) -> dict[str, list[dict[str, Any]]]:
    """R^2 (and for a state network the Assumption-1 error) of the validation samples in each
    of ``bins`` equal slices of every parameter's box: where over the box the network is worse."""
    out: dict[str, list[dict[str, Any]]] = {}
    for i, name in enumerate(problem.parameters):
        edges = np.linspace(problem.p_lb[i], problem.p_ub[i], bins + 1)
        rows = []
        for b in range(bins):
            sel = (P[:, i] >= edges[b]) & ((P[:, i] < edges[b + 1]) if b < bins - 1 else (P[:, i] <= edges[b + 1]))
            row: dict[str, Any] = {"range": [float(edges[b]), float(edges[b + 1])], "samples": int(sel.sum())}
            if sel.sum() >= 2:
                row["r2"] = r2_score(y[sel], pred[sel])
                if kind == "state":
                    err = np.abs(pred[sel] - y[sel]).max(axis=1)
                    row.update(max_inf_error=float(err.max()), fraction_within_gamma=float(np.mean(err < gamma)))
            rows.append(row)
        out[name] = rows
    return out


def closed_loop_rank(net: MLP, problem: Problem, kind: str, horizon: int, tail: int) -> dict[str, Any]:
    """Closed-loop result used to rank seeds: feasible first, then longer survival, then ending
    at the regulated point, then J."""
    from .controllers import ImitationController, PythonMPC
    from .ocp import OCP, OCPSpec
    from .simulate import run_closed_loop

    ctrl = KIND_CONTROLLER[kind]
    if net.heads > 1 and variants.get(ctrl).tail_bounds == variants.BOUNDS_HARD:
        ctrl = variants.DEFAULT  # hard bounds on a soft minimum of heads are not defined
    if not variants.get(ctrl).optimising:
        controller = ImitationController(problem, net)
    else:
        controller = PythonMPC(OCP(problem, OCPSpec(ctrl, horizon, tail), net))
    # with parameters: a change of them half way (the setpoint step of pendulum_setpoint), so the
    # ranking sees the network away from the nominal parameters
    from .parameters import default_schedule

    s = run_closed_loop(problem, controller, schedule=default_schedule(problem, problem.steps)).summary()
    ranked = {k: s[k] for k in ("feasible", "steps_taken", "first_failure_step", "cost", "max_input_violation", "max_state_violation", "final_state_norm")}
    return ranked if ctrl == KIND_CONTROLLER[kind] else {**ranked, "controller": ctrl}


def rank_key(closed_loop: dict[str, Any]) -> tuple:
    """A loop that ends away from the regulated point (the summary's ``stabilised``) ranks after
    one that reaches it, whatever its J: a low J can come from stopping short of a setpoint step."""
    from .simulate import STABILISED_TOL

    reached = closed_loop.get("final_state_norm", 0.0) < STABILISED_TOL  # records from before carry no norm
    return (not closed_loop["feasible"], -closed_loop["steps_taken"], not reached, closed_loop["cost"])


_W: dict[str, Any] = {}


def init_worker(data_path: str, queue) -> None:
    """A worker's state for :func:`seed_job`: the data set and its problem, loaded once."""
    data = load_dataset(data_path)
    _W.update(data=data, problem=data.problem(), queue=queue)


def network_metadata(problem: Problem, spec: TrainSpec, result: dict[str, Any], *, horizon: int, tail: int,
                     gamma: float, data_hash: str, data_command: str | None, train_command: str | None, seeds: int,
                     keep: int, **extra: Any) -> dict[str, Any]:
    """What a saved network says about itself: its problem (embedded), the data and the exact
    commands that made it, its training settings and metrics (``result`` of :func:`train_one_seed`)."""
    return {"kind": spec.kind, "activation": "tanh", "hidden": list(spec.hidden), "heads": spec.heads, "problem": problem.name,
            **({"parameters": list(problem.parameters), "p_lb": problem.p_lb.tolist(), "p_ub": problem.p_ub.tolist()}
               if problem.n_p else {}),
            "problem_digest": problem.digest(), "problem_description": problem.describe(),
            "state_names": list(problem.state_names), "horizon": horizon, "tail": tail, "gamma": gamma,
            "data_hash": data_hash, "data_command": data_command, "train_command": train_command,
            "training": {**dataclasses.asdict(spec), "hidden": list(spec.hidden), "seed": result["seed"], "seeds": seeds,
                         "keep": keep, "seconds": result["train_seconds"]},
            "metrics": result["metrics"], "closed_loop": result["closed_loop"],
            # the record scripts/anchor_network.py writes too: the output shift, and the command that made it
            **({"anchor": {"shift": result["anchor_shift"], "command": train_command}}
               if result.get("anchor_shift") is not None else {}),
            **extra}


def train_one_seed(data: Dataset, problem: Problem, spec: TrainSpec, seed: int, progress=None) -> dict[str, Any]:
    """Fit one seed, then its validation metrics (R^2, Assumption 1) and its closed-loop rank:
    plain data (arrays and numbers), so that a worker process or a Dask task can return it."""
    x, y = features_labels(problem, data, spec.kind, "train")
    t0 = time.perf_counter()
    net = fit(x, y, spec, seed, progress,
              tail_cost_terms(problem, data, "train") if spec.optimism_weight or spec.heads > 1 else None,
              closed_loop_sample_weights(data, spec.kind, "train", spec.closed_loop_weight),
              initial_network(spec, problem, x.shape[1], y.shape[1]))
    anchor_shift = anchor_at_reference(net, problem) if spec.anchor else None
    if problem.n_p:  # what the controllers check a network's inputs against (as its saved metadata says)
        net.metadata["parameters"] = list(problem.parameters)
    seconds = time.perf_counter() - t0
    metrics = evaluate(net, problem, data, spec.kind, float(data.meta["gamma"]))
    cl = closed_loop_rank(net, problem, spec.kind, data.horizon, data.tail)
    return {"seed": seed, "weights": net.weights, "biases": net.biases,
            "scaling": (net.in_mean, net.in_std, net.out_mean, net.out_std),
            "metrics": metrics, "closed_loop": cl, "train_seconds": seconds, "anchor_shift": anchor_shift}


def seed_job(args: tuple[TrainSpec, int]) -> dict[str, Any]:
    """One seed on a worker set up by :func:`init_worker`; epochs are reported on its queue."""
    spec, seed = args
    data, problem, queue = _W["data"], _W["problem"], _W["queue"]
    last = [0]

    def progress(epoch, loss):
        if queue is not None:
            queue.put((seed, epoch - last[0], loss))
        last[0] = epoch

    return train_one_seed(data, problem, spec, seed, progress)


def train(data_path: str | Path, spec: TrainSpec, *, seeds: int, keep: int, out_dir: str | Path,
          workers: int | None = None, progress: bool = True, command: str | None = None,
          problem: Problem | str | None = None, scheduler: str | None = None, first_seed: int = 0) -> dict[str, Any]:
    """Train ``seeds`` networks (seeds ``first_seed`` .. ``first_seed + seeds - 1``, so that a
    later run can add new seeds without repeating the first ones) on a data set; the problem comes from the data set itself
    (``problem``, if given, must be the same one). The seeds run on ``workers`` local processes
    or on the Dask cluster at ``scheduler`` (:mod:`nhcodegen.parallel`)."""
    spec.check()
    if seeds < 1 or not 1 <= keep <= seeds:
        raise NhError(f"seeds {seeds} keep {keep}: need 1 <= keep <= seeds", args_named=("seeds", "keep"))
    if first_seed < 0:
        raise NhError(f"first seed {first_seed}: must be >= 0", args_named=("first_seed",))
    data = load_dataset(data_path)
    made_for = data.problem(f"data file {data_path}")
    if problem is not None:
        check_same_problem(made_for, as_problem(problem), f"data file {data_path}")
    problem = made_for
    if spec.anchor:  # refused before any seed is trained
        check_anchor(problem)
    # a weight without closed-loop samples, or an init that does not fit the data: refused here,
    # before any worker starts (each worker loads both again for its own fit)
    x, y = features_labels(problem, data, spec.kind, "train")
    closed_loop_sample_weights(data, spec.kind, "train", spec.closed_loop_weight)
    init = initial_network(spec, problem, x.shape[1], y.shape[1])
    if init is not None:  # a fine-tune keeps the layer widths of the network it starts from
        spec = dataclasses.replace(spec, hidden=tuple(W.shape[0] for W in init.weights[:-1]))
    out_dir = Path(out_dir)
    created = not out_dir.exists()
    ensure_writable_dir(out_dir, "-o")
    workers = min(seeds, workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    losses: dict[int, float] = {}
    try:
        with progress_bar(progress, seeds * spec.epochs, f"train {spec.kind}", "epoch", smoothing=0.05) as bar, \
                open_runner(workers, scheduler) as runner:
            def show(message: tuple[int, int, float]) -> None:
                seed, epochs, loss = message
                losses[seed] = loss
                bar.update(epochs)
                bar.set_postfix(loss=f"{min(losses.values()):.2e}")

            workers = runner.workers
            results = runner.map(seed_job, [(spec, s) for s in range(first_seed, first_seed + seeds)], initializer=init_worker,
                                 initargs=(str(Path(data_path).absolute()),), on_message=show if bar else None)
    except BaseException:
        if created:  # a failed or interrupted run leaves no empty output directory
            with contextlib.suppress(OSError):
                out_dir.rmdir()
        raise
    elapsed = time.perf_counter() - t0
    results.sort(key=lambda r: (rank_key(r["closed_loop"]), r["seed"]))
    kept = results[:keep]
    base = f"{problem.name}_{spec.kind}_{data.horizon}_{data.tail}"
    # a fine-tune's result says what it started from: that network's digest and how it was made
    provenance = {} if init is None else {"init_network": {
        "path": str(spec.init), "digest": init.digest(),
        **{k: init.metadata[k] for k in ("recipe", "train_command", "data_command", "init_network") if k in init.metadata}}}
    saved = []
    for rank, r in enumerate(kept):
        meta = network_metadata(problem, spec, r, horizon=data.horizon, tail=data.tail, gamma=data.meta["gamma"],
                                data_hash=data.meta["content_hash"], data_command=data.meta.get("command"),
                                train_command=command, seeds=seeds, keep=keep, rank=rank, **provenance)
        net = MLP(r["weights"], r["biases"], *r["scaling"], meta)
        path = net.save(out_dir / f"{base}_seed{r['seed']}.npz")
        saved.append(str(path))
    report = {"kind": spec.kind, "data": str(data_path), "seconds": elapsed, "workers": workers,
              "seeds": [{"seed": r["seed"], "kept": r in kept, **r["metrics"], "closed_loop": r["closed_loop"],
                         "train_seconds": r["train_seconds"]} for r in sorted(results, key=lambda r: r["seed"])],
              "kept": saved, "best": saved[0]}
    write_text_atomic(out_dir / f"{base}_train.json", json.dumps(report, indent=2, sort_keys=True) + "\n")
    return report
