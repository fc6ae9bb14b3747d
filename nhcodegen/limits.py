"""Upper bounds on every size a command takes, checked before any work starts.

A horizon of a million stages or a billion hidden units is a typo, not a study: without a
bound it grows memory for minutes before failing. Each limit can be lifted with its
environment variable (``NHCODEGEN_MAX_HORIZON=5000 nhcodegen build ...``).
"""

from __future__ import annotations

import os

from .errors import NhError

# size: (smallest, default largest, what it is); the largest is NHCODEGEN_MAX_<SIZE>
LIMITS: dict[str, tuple[int, int, str]] = {
    "horizon": (1, 1000, "stages with the real model"),
    "tail": (0, 1000, "network tail stages"),
    "steps": (1, 100_000, "closed-loop steps"),
    "samples": (1, 10_000_000, "training samples"),
    "val": (0, 10_000_000, "validation samples"),
    "starts": (1, 100_000, "random initial states"),
    "workers": (1, 256, "worker processes"),
    "hidden": (1, 4096, "units of a hidden layer"),
    "layers": (1, 32, "hidden layers"),
    "heads": (1, 16, "heads of a state network"),
    "seeds": (1, 1000, "training seeds"),
    "epochs": (1, 1_000_000, "training epochs"),
    "batch_size": (1, 10_000_000, "mini-batch size"),
}


def env_name(size: str) -> str:
    return f"NHCODEGEN_MAX_{size.upper()}"


def largest(size: str) -> int:
    """The upper bound of ``size``: its environment variable, else the default."""
    default = LIMITS[size][1]
    raw = os.environ.get(env_name(size))
    if raw is None or not raw.strip():
        return default
    try:
        value = int(raw)
    except ValueError:
        raise NhError(f"{env_name(size)}={raw!r}: must be an integer") from None
    if value < LIMITS[size][0]:
        raise NhError(f"{env_name(size)}={raw!r}: must be at least {LIMITS[size][0]}")
    return value


def check(size: str, value: int, name: str | None = None) -> int:
    """``value`` within the bounds of ``size``, else an NhError naming ``name`` (default
    ``--size``), the limit, and how to lift it."""
    name = name or f"--{size.replace('_', '-')}"
    low, _, what = LIMITS[size]
    if value < low:
        raise NhError(f"{name} {value}: must be {'a positive integer' if low == 1 else f'at least {low}'}")
    high = largest(size)
    if value > high:
        raise NhError(f"{name} {value}: more {what} than the limit {high}; "
                      f"set {env_name(size)}={value} to lift it")
    return value
