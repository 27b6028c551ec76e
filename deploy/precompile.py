"""Compile setloc's numba kernels into their on-disk cache, once, at install (``make venv``).

Every kernel is compiled with ``cache=True``: the first process that calls it on a fresh checkout
compiles it (about 135 s for all of them on one core of the development machine, 0.6 s loaded from
the cache after), so without this step the first stack, evaluation or test run pays for it. The
kernels fall in three independent groups compiled by separate processes at once: the positioner's
(pseudoranges and the facet road), the horizon's (heading slices, the horizon contractor, the road
raster) and the rest (the predictor, the CPF's distance grid, the message checks).

    python -m deploy.precompile
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor


def _scenario():
    from sim_feeder.generate import simulate
    from sim_feeder.scenario import load_scenario

    return simulate(load_scenario("paris-short"))


def positioner_kernels() -> str:
    from shared.estimators.positioner import Positioner, PositionerConfig

    sim = _scenario()
    Positioner(sim.drivable_map(), PositionerConfig()).warm_up()
    return "positioner"


def horizon_kernels() -> str:
    from shared.estimators.horizon import RobustEstimator

    sim = _scenario()
    RobustEstimator(sim.odometry_bounds(), sim.drivable_map()).warm_up()
    return "horizon"


def other_kernels() -> str:
    import numpy as np

    from shared.estimators.cpf import RoadLikelihood
    from shared.estimators.predictor import Predictor, PredictorConfig
    from shared.protocol.messages import PoseDomain

    sim = _scenario()
    Predictor(sim.odometry_bounds(), sim.drivable_map(), PredictorConfig()).warm_up()
    RoadLikelihood(sim.drivable_map())  # its distance grid
    PoseDomain.model_validate(
        {"t": 0.0, "source": "predictor", "mode": "initializing", "boxes": np.zeros((0, 6)), "R": 1.0}
    )
    return "predictor, CPF, messages"


def main() -> int:
    t0 = time.monotonic()
    print(
        "compiling setloc's numba kernels into their cache (once; 1–2 min on a fresh install) …", flush=True
    )
    groups = (positioner_kernels, horizon_kernels, other_kernels)
    with ProcessPoolExecutor(max_workers=min(len(groups), os.cpu_count() or 1)) as pool:
        for done in pool.map(_run, groups):
            print(f"  {done}", flush=True)
    print(f"kernels compiled in {time.monotonic() - t0:.0f} s", flush=True)
    return 0


def _run(group) -> str:
    t0 = time.monotonic()
    name = group()
    return f"{name}: {time.monotonic() - t0:.0f} s"


if __name__ == "__main__":
    sys.exit(main())
