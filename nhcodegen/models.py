"""The networks that ship with the package (trained by the project's own pipeline).

The pendulum networks for (M, tail) = (8, 22) live in ``nhcodegen/data``, and the state network
of ``examples/models/pendulum_setpoint.py`` (trained over its setpoint p_ref) and of
``examples/models/pendulum_mass.py`` (over the pole mass), and the state networks of
``examples/models/torque_pendulum.py`` and ``examples/models/planar_quadrotor.py`` for their
own horizons ((15, 45) and (6, 14)); their metadata
holds the exact ``datagen`` and ``train`` commands that produced them.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import NhError

SHIPPED = {("pendulum", "state", 8, 22): "pendulum_state_8_22.npz",
           ("pendulum", "cost", 8, 22): "pendulum_cost_8_22.npz",
           ("pendulum", "imitation", 8, 22): "pendulum_imitation_8_22.npz",
           ("pendulum_setpoint", "state", 8, 22): "pendulum_setpoint_state_8_22.npz",
           ("pendulum_mass", "state", 8, 22): "pendulum_mass_state_8_22.npz",
           ("torque_pendulum", "state", 15, 45): "torque_pendulum_state_15_45.npz",
           ("planar_quadrotor", "state", 6, 14): "planar_quadrotor_state_6_14.npz"}


def controller_network(problem, controller: str, horizon: int, tail: int, model: str | None):
    """The network a controller needs (None for baseline/short): ``model`` or the shipped one."""
    from .network import load_network
    from .variants import NETWORK_KIND

    kind = NETWORK_KIND.get(controller)
    if kind is None:
        return None
    return load_network(model or default_model(problem, kind, horizon, tail), kind=kind)


def default_model(problem, kind: str, horizon: int, tail: int) -> Path:
    # the imitation network maps x_0 -> u_0: it has no horizon of its own (any shipped one of the problem)
    if kind == "imitation":
        name = next((f for (prob, k, _, _), f in SHIPPED.items() if prob == problem.name and k == kind), None)
    else:
        name = SHIPPED.get((problem.name, kind, horizon, tail))
    path = Path(str(resources.files("nhcodegen.data").joinpath(name))) if name else None
    if path is None or not path.is_file():
        raise NhError(f"no shipped {kind} network for problem {problem.name!r} with horizon {horizon}, tail {tail}: "
                      "train one (nhcodegen datagen, then nhcodegen train) and pass --model FILE")
    return path
