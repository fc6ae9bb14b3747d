"""The tail networks: a safe file format and the CasADi rebuild.

A network file is one ``.npz`` holding only numeric arrays (weights, biases,
standardisation) and one JSON string of metadata; it is read with
``allow_pickle=False``, so loading a file never runs code.

    y = out_mean + out_std * (W_L tanh(... tanh(W_1 (x - in_mean) / in_std + b_1) ...) + b_L)
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .errors import NetworkFileError
from .files import savez_deterministic

FORMAT = "nhcodegen-mlp"
FORMAT_VERSION = 1
KINDS = ("state", "cost", "imitation")
ACTIVATIONS = ("tanh",)


@dataclasses.dataclass
class MLP:
    weights: list[np.ndarray]  # W_j of shape (n_out_j, n_in_j)
    biases: list[np.ndarray]
    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray
    metadata: dict[str, Any]

    @property
    def n_in(self) -> int:
        return self.weights[0].shape[1]

    @property
    def n_out(self) -> int:
        return self.weights[-1].shape[0]

    @property
    def kind(self) -> str:
        return self.metadata["kind"]

    @property
    def heads(self) -> int:
        """How many candidate tails a state network gives, side by side in its output (the
        controller's tail cost is their soft minimum; 1: one tail, the paper's network)."""
        return int(self.metadata.get("heads", 1))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Evaluate in numpy, for a single point (n_in,) or a batch (B, n_in)."""
        z = (np.asarray(x, dtype=float) - self.in_mean) / self.in_std
        for j, (W, b) in enumerate(zip(self.weights, self.biases)):
            z = z @ W.T + b
            if j < len(self.weights) - 1:
                z = np.tanh(z)
        return self.out_mean + self.out_std * z

    def casadi_function(self, name: str = "tail_net", symbolic=ca.MX) -> ca.Function:
        """The same network as a CasADi function (no libtorch anywhere).

        MX by default: the layers stay matrix-vector products, so the generated C of the
        network and of its derivatives is loops over the weight matrices. The SX form
        unrolls every multiply-add of the first and second derivatives: for the (8, 22)
        state network 4.6 MB of C and ~100 s of gcc, against 0.75 MB and ~10 s."""
        x = symbolic.sym("x", self.n_in)
        z = (x - ca.DM(self.in_mean)) / ca.DM(self.in_std)
        for j, (W, b) in enumerate(zip(self.weights, self.biases)):
            z = ca.mtimes(ca.DM(W), z) + ca.DM(b)
            if j < len(self.weights) - 1:
                z = ca.tanh(z)
        y = ca.DM(self.out_mean) + ca.DM(self.out_std) * z
        return ca.Function(name, [x], [y], ["x"], ["y"])

    def digest(self) -> str:
        """Hash of the numbers that define the function (metadata excluded)."""
        h = hashlib.sha256()
        for arr in [*self.weights, *self.biases, self.in_mean, self.in_std, self.out_mean, self.out_std]:
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        return h.hexdigest()

    def save(self, path: str | Path) -> Path:
        """Write atomically: a crash leaves either the old file or the new one."""
        path = Path(path)
        arrays = {"in_mean": self.in_mean, "in_std": self.in_std, "out_mean": self.out_mean, "out_std": self.out_std}
        for j, (W, b) in enumerate(zip(self.weights, self.biases)):
            arrays[f"W{j}"] = np.asarray(W, dtype=float)
            arrays[f"b{j}"] = np.asarray(b, dtype=float)
        meta = dict(self.metadata, format=FORMAT, format_version=FORMAT_VERSION, layers=len(self.weights), digest=self.digest())
        arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
        savez_deterministic(path, arrays)
        return path


def load_network(path: str | Path, *, kind: str | None = None, n_in: int | None = None, n_out: int | None = None) -> MLP:
    """Load and check a network file; every failure names the file and what is wrong."""
    path = Path(path)
    where = f"network file {path}"
    if not path.is_file():
        raise NetworkFileError(f"{where}: does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, io.UnsupportedOperation) as exc:
        raise NetworkFileError(f"{where}: not a readable .npz network ({type(exc).__name__}); retrain or re-download it") from None
    if "metadata" not in arrays:
        raise NetworkFileError(f"{where}: has no metadata entry; it was not written by nhcodegen train")
    try:
        meta = json.loads(str(arrays["metadata"]))
    except json.JSONDecodeError:
        raise NetworkFileError(f"{where}: metadata is not valid JSON") from None
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise NetworkFileError(f"{where}: format {meta.get('format')!r} v{meta.get('format_version')!r}, expected {FORMAT!r} v{FORMAT_VERSION}")
    if meta.get("kind") not in KINDS:
        raise NetworkFileError(f"{where}: kind {meta.get('kind')!r} is not one of {', '.join(KINDS)}")
    if meta.get("activation", "tanh") not in ACTIVATIONS:
        raise NetworkFileError(f"{where}: activation {meta.get('activation')!r} is not supported")
    layers = meta.get("layers")
    if not isinstance(layers, int) or layers < 1:
        raise NetworkFileError(f"{where}: metadata 'layers' is missing or invalid")
    try:
        weights = [arrays[f"W{j}"].astype(float) for j in range(layers)]
        biases = [arrays[f"b{j}"].astype(float) for j in range(layers)]
        scaling = {k: arrays[k].astype(float).reshape(-1) for k in ("in_mean", "in_std", "out_mean", "out_std")}
    except KeyError as exc:
        raise NetworkFileError(f"{where}: array {exc.args[0]} is missing") from None
    prev = weights[0].shape[1] if weights[0].ndim == 2 else -1
    for j, (W, b) in enumerate(zip(weights, biases)):
        if W.ndim != 2 or W.shape[1] != prev or b.shape != (W.shape[0],):
            raise NetworkFileError(f"{where}: layer {j} has inconsistent shapes W{W.shape} b{b.shape}")
        prev = W.shape[0]
    heads = meta.get("heads", 1)
    if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1 or (heads > 1 and meta["kind"] != "state"):
        raise NetworkFileError(f"{where}: metadata 'heads' {heads!r} is not a positive integer (above 1 for state networks only); "
                               "retrain it with nhcodegen train --heads K")
    if weights[-1].shape[0] % heads:
        raise NetworkFileError(f"{where}: {weights[-1].shape[0]} outputs do not split into {heads} heads; "
                               "retrain it with nhcodegen train --heads K")
    net = MLP(weights, biases, scaling["in_mean"], scaling["in_std"], scaling["out_mean"], scaling["out_std"], meta)
    if scaling["in_mean"].size != net.n_in or scaling["in_std"].size != net.n_in:
        raise NetworkFileError(f"{where}: input scaling has the wrong size")
    if scaling["out_mean"].size != net.n_out or scaling["out_std"].size != net.n_out:
        raise NetworkFileError(f"{where}: output scaling has the wrong size")
    for name, arr in [*((f"W{j}", W) for j, W in enumerate(weights)), *((f"b{j}", b) for j, b in enumerate(biases)), *scaling.items()]:
        if not np.isfinite(arr).all():
            raise NetworkFileError(f"{where}: {name} contains NaN or Inf")
    if (scaling["in_std"] <= 0).any() or (scaling["out_std"] <= 0).any():
        raise NetworkFileError(f"{where}: standardisation has a non-positive scale")
    if meta.get("digest") not in (None, net.digest()):
        raise NetworkFileError(f"{where}: weights do not match the stored digest (file altered or corrupt)")
    if kind is not None and net.kind != kind:
        raise NetworkFileError(f"{where}: is a {net.kind!r} network, this controller needs a {kind!r} network")
    if n_in is not None and net.n_in != n_in:
        raise NetworkFileError(f"{where}: takes {net.n_in} inputs, the problem needs {n_in}")
    if n_out is not None and net.n_out != n_out:
        raise NetworkFileError(f"{where}: gives {net.n_out} outputs, this horizon needs {n_out} (check --horizon/--tail against the network's M={meta.get('horizon')}, tail={meta.get('tail')})")
    return net


def _block_diagonal(blocks: list[np.ndarray]) -> np.ndarray:
    out = np.zeros((sum(b.shape[0] for b in blocks), sum(b.shape[1] for b in blocks)))
    row = col = 0
    for b in blocks:
        out[row:row + b.shape[0], col:col + b.shape[1]] = b
        row, col = row + b.shape[0], col + b.shape[1]
    return out


def _same_scaling(a: MLP, b: MLP) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("in_mean", "in_std", "out_mean", "out_std"))


def side_by_side(nets: list[MLP]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The weights and biases of one MLP that computes all of ``nets`` at once, their outputs
    concatenated: first layers stacked, the others block-diagonal (same input, same depth)."""
    weights = [np.vstack([n.weights[0] for n in nets])]
    biases = [np.concatenate([n.biases[0] for n in nets])]
    for j in range(1, len(nets[0].weights)):
        weights.append(_block_diagonal([n.weights[j] for n in nets]))
        biases.append(np.concatenate([n.biases[j] for n in nets]))
    return weights, biases


def with_heads(nets: list[MLP], metadata: dict[str, Any]) -> MLP:
    """One state network whose heads are ``nets`` (each one tail, the same standardisation)."""
    first = nets[0]
    for n in nets[1:]:
        if not _same_scaling(n, first):
            raise NetworkFileError("heads with different standardisations: give every head the first's (train them together)")
    weights, biases = side_by_side(nets)
    meta = dict(metadata, heads=len(nets), hidden=[w.shape[0] for w in weights[:-1]])
    return MLP(weights, biases, first.in_mean, first.in_std, np.tile(first.out_mean, len(nets)),
               np.tile(first.out_std, len(nets)), meta)


def average(nets: list[MLP]) -> MLP:
    """One MLP whose output is the mean of the networks' outputs, exactly: their first layers
    stacked, the hidden layers block-diagonal, the last layer the mean of theirs. They must
    share kind, layer count, input and output sizes and scaling (networks trained on one data
    set do). The result's metadata is the first network's, with its hidden widths and
    ``average_of``, the digests of the networks averaged."""
    if not nets:
        raise NetworkFileError("average of no networks: name at least one")
    first = nets[0]
    if any(n.heads > 1 for n in nets):
        raise NetworkFileError("average of networks with several heads: their heads need not match; average one-head networks")
    for n in nets[1:]:
        same = (n.kind == first.kind and len(n.weights) == len(first.weights) and n.n_in == first.n_in
                and n.n_out == first.n_out and _same_scaling(n, first))
        if not same:
            raise NetworkFileError(f"network {n.digest()[:8]}: its kind, layers, sizes or scaling differ from network "
                                   f"{first.digest()[:8]}'s; average networks trained on the same data only")
    weights, biases = side_by_side(nets)
    # every network's layers side by side, then their outputs averaged: one more (linear) layer
    # folded into the last, so a network without hidden layers averages the same way
    mean = np.hstack([np.eye(first.n_out)] * len(nets)) / len(nets)
    weights[-1], biases[-1] = mean @ weights[-1], mean @ biases[-1]
    meta = dict(first.metadata, hidden=[w.shape[0] for w in weights[:-1]], average_of=[n.digest() for n in nets])
    return MLP(weights, biases, first.in_mean, first.in_std, first.out_mean, first.out_std, meta)
