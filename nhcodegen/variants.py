"""The controller variants: one typed table, the single source of what a variant is.

The OCP builder (:mod:`nhcodegen.ocp`) composes a variant's terms from these properties, not
from its name; the CLI's choices, training's kinds, the shipped-network lookup, the KKT solver
choice and the paper reproduction's rows are derived from the table. Adding a variant is one
row here, plus its terms in ``ocp.py`` if it needs a kind of term no variant has yet.
"""

from __future__ import annotations

import dataclasses

from .errors import NhError

# what closes the problem after the M real stages
TAIL_NONE = "none"              # nothing (baseline, short) or a cost network's estimate (cost)
TAIL_STATES = "states"          # the state network's predicted states x~_{M+1..N}, costed
TAIL_TIGHTENED = "tightened"    # real stages with the box tightened by gamma (Phi_gamma)

# bounds on the network's predicted tail states
BOUNDS_NONE = "none"
BOUNDS_HARD = "hard"            # constraint rows x_lb <= x~ <= x_ub
BOUNDS_SOFT = "soft"            # a smoothed L1 penalty on their violation (ocp.SOFT_TAIL_PENALTY)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One controller of the paper (or the data-generation OCP).

    network: the network it needs ("state", "cost", "imitation") or None. tail: what follows
    the M real stages. tail_bounds: for a predicted tail, how the state box applies to it.
    terminal_weight: the weight of x_M ("P", the problem's terminal weight, when x_M ends the
    horizon; "Q" when a tail follows). optimising: solves an OCP (imitation does not).
    full_horizon: its real horizon defaults to the problem's N (else to M). paper: one of the
    paper's six controllers (the reproduction's rows); user: offered on the command line.
    """

    name: str
    label: str
    network: str | None
    tail: str
    tail_bounds: str = BOUNDS_NONE
    terminal_weight: str = "P"
    optimising: bool = True
    full_horizon: bool = False
    paper: bool = True
    user: bool = True

    @property
    def needs_tail(self) -> bool:
        return self.tail != TAIL_NONE or self.network == "cost"


VARIANTS: tuple[Variant, ...] = (
    Variant("baseline", "Baseline", None, TAIL_NONE, full_horizon=True),
    Variant("short", "Short Horizon", None, TAIL_NONE),
    Variant("cost", "Cost-Estimation", "cost", TAIL_NONE, terminal_weight="Q"),
    Variant("nh", "Neural Horizon", "state", TAIL_STATES, BOUNDS_HARD, terminal_weight="Q"),
    Variant("nh-nobounds", "Neural Horizon w/o s.b.", "state", TAIL_STATES, terminal_weight="Q"),
    Variant("nh-soft", "Neural Horizon, soft tail bounds", "state", TAIL_STATES, BOUNDS_SOFT, terminal_weight="Q",
            paper=False),
    Variant("imitation", "Imitation Controller", "imitation", TAIL_NONE, terminal_weight="Q", optimising=False),
    Variant("phi_gamma", "Phi_gamma (data generation)", None, TAIL_TIGHTENED, paper=False, user=False),
)
BY_NAME: dict[str, Variant] = {v.name: v for v in VARIANTS}

# The controller `build`, `robustness` and the main job use without --controller: the neural
# horizon with its tail bounds as a penalty, so a wrong prediction cannot make a solve
# infeasible (docs/robustness.md: from random starts it stabilises 93-99 % where nh, the paper's
# hard bounds, stabilised 73-74 %; the same nominal swing-up and solve).
DEFAULT = "nh-soft"

CONTROLLERS = tuple(v.name for v in VARIANTS if v.user)                   # simulate
OPTIMISING = tuple(v.name for v in VARIANTS if v.user and v.optimising)   # build, robustness
PAPER = tuple(v.name for v in VARIANTS if v.paper)                        # reproduce's rows
NETWORK_KIND = {v.name: v.network for v in VARIANTS if v.network}
# the controller whose closed loop ranks the trained seeds of each network kind
RANKED_BY = {"state": "nh", "cost": "cost", "imitation": "imitation"}


def get(name: str) -> Variant:
    variant = BY_NAME.get(name)
    if variant is None:
        raise NhError(f"controller {name!r}: unknown; choose one of {', '.join(CONTROLLERS)}")
    return variant


def default_horizons(name: str, problem, horizon: int | None = None) -> tuple[int, int]:
    """(horizon with the real model, network tail) from the problem's N and M; a given horizon
    keeps the tail reaching to N (the command line's --horizon without --tail)."""
    variant = get(name)
    if horizon is None:
        horizon = problem.horizon if variant.full_horizon else problem.short_horizon
    return horizon, (problem.horizon - horizon) if variant.needs_tail else 0
