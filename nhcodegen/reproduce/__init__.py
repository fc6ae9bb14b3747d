"""``nhcodegen reproduce``: the paper's whole study in one command, as a self-contained report.

Phases (each cached by content hash under ``OUT/cache``, so an interrupted run resumes
where it stopped; a finished task is never redone unless its inputs change):

* ``data``   the Phi_gamma data set (:func:`nhcodegen.dataset.generate`, parallel chains);
* ``train``  state, cost and imitation networks, every seed a task (fit, evaluate,
             closed-loop rank of :mod:`nhcodegen.train`), the best ``keep`` by closed loop;
* ``build``  one generated C controller per optimisation-based controller and network;
* ``closed`` Table III: every controller with every kept network, each optimisation-based
             one in both backends (pure Python, and the generated C through cffi), the
             C and Python runs of one controller back to back in one task (ABBA order),
             so that a noisy machine slows both alike;
* ``sweep``  Fig. 2: the baseline's trajectory cost against its horizon N.

The report (``report.md``, ``report.json``, PNGs) is rebuilt from the cached results at the
end of every run. Every number in ``report.md`` is computed from records in
``report.json`` (every closed-loop summary and per-step solve time is there).

Jobs are top-level functions of plain data (problem spec string, paths, ints), so they
run the same on local processes (``--workers``) and on a Dask distributed cluster
(``--scheduler ADDRESS``; the workers must see the output directory at the same path),
through the runner protocol of :mod:`nhcodegen.parallel` that ``datagen``, ``train`` and
``robustness`` use too; the data chains run inside :func:`~nhcodegen.dataset.generate`.

The package: :mod:`.study` (settings, cache, jobs, phases), :mod:`.tables` (Tables II and
III, the sweep, number formats), :mod:`.figures`, :mod:`.discussion` and :mod:`.report`
(``report.json`` and ``report.md``); this module is the entry point.

Prior work outside the cache (``--reuse DIR``, default ``data`` and ``models``) is reused
only when it is provably the same: a data set whose stored settings and problem digest
equal the requested ones (its content hash is verified on load), and a network set
(``<problem>_<kind>_<M>_<tail>_train.json`` of ``nhcodegen train``) whose every kept
network was trained on a data set with the same content hash, for the same problem, with
the same training settings, seed count and keep count.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Sequence

from ..errors import NhError
from ..files import write_text_atomic
from ..parallel import check_scheduler_address, open_runner
from .report import build_report, render_markdown
from .study import FULL, PHASE_NEEDS, PHASES, QUICK, Settings, Study, jsonable, write_json

__all__ = ["FULL", "PHASES", "QUICK", "Settings", "Study", "reproduce", "resolve_phases"]


def resolve_phases(spec: str | Sequence[str] | None) -> list[str]:
    if spec is None or spec == "all":
        return list(PHASES)
    wanted = [p.strip() for p in spec.split(",")] if isinstance(spec, str) else list(spec)
    bad = [p for p in wanted if p not in PHASES]
    if bad:
        raise NhError(f"--phases {','.join(wanted)}: unknown phase {bad[0]!r}; choose from {', '.join(PHASES)} or all")
    closure = set(wanted)
    for p in wanted:
        closure.update(PHASE_NEEDS[p])
    return [p for p in PHASES if p in closure]


def reproduce(out_dir: str | Path = "report", *, quick: bool = False, settings: Settings | None = None,
              workers: int | None = None, scheduler: str | None = None, reuse: Sequence[str | Path] | None = None,
              phases: str | Sequence[str] | None = None, progress: bool = True, command: str | None = None) -> dict:
    """Run the study and write ``report.md``, ``report.json`` and the PNGs into ``out_dir``."""
    started = time.perf_counter()
    settings = settings or (QUICK if quick else FULL)
    if workers is not None and workers < 1:
        raise NhError(f"workers {workers}: must be at least 1", args_named=("workers",))
    workers = workers or os.cpu_count() or 1
    phase_list = resolve_phases(phases)
    out = Path(out_dir)
    from ..build import check_output_path

    check_output_path(out.absolute())  # builds go beneath it
    if scheduler is not None:
        check_scheduler_address(scheduler)
    missing = [str(d) for d in reuse or () if not Path(d).is_dir()]  # the defaults may be absent, a named one not
    if missing:
        raise NhError(f"--reuse {missing[0]}: no such directory; give a directory of earlier data sets or networks")
    reuse_dirs = [Path(d) for d in (("data", "models") if reuse is None else reuse)]
    runner = open_runner(workers, scheduler)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        runner.close()
        raise NhError(f"-o {out}: cannot create the report directory ({exc.strerror})") from None
    try:
        study = Study(settings, out, runner, workers=workers, reuse=reuse_dirs, progress=progress, command=command,
                      scheduler=scheduler)
        for phase in phase_list:
            getattr(study, f"phase_{phase}")()
        rep = build_report(study, started, phase_list, runner.description)
    finally:
        runner.close()
    rep = jsonable(rep)
    write_json(out / "report.json", rep)
    write_text_atomic(out / "report.md", render_markdown(rep))
    return rep
