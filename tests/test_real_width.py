"""The width bench's decomposition on the Berlin drive (the shipped Hong Kong model): the truth's
clocks only narrow a fix, every stage holds the truth where its bounds do, and the width figures
measure the domain they are given. The whole bench: ``python bench/real_width.py``."""

from __future__ import annotations

import numpy as np
import pytest

from bench.lib.real_data import drive_run, sources
from bench.real_width import Probes, widths
from shared.gnss.error_model import MODELS, ErrorModel, TruthTable
from tests.conftest import SHARED_DATA

GNSS = SHARED_DATA / "gnss"
pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(not GNSS.is_dir(), reason=f"the real GNSS recordings are not here ({GNSS} is absent)"),
]


@pytest.fixture(scope="module")
def berlin():
    from deploy.evaluate import EvalSettings, _positioner_config

    model = ErrorModel.load(MODELS / "hong-kong.toml")
    run = drive_run("berlin", sources(SHARED_DATA)["berlin"], model, duration_s=40.0)
    cfg = _positioner_config(EvalSettings("berlin", SHARED_DATA), model)
    table = TruthTable(run.truth)
    epochs = [ep for ep in run.epochs if table.at(ep.t) is not None and len(ep.sats) >= 6]
    assert len(epochs) >= 10, "the first 40 s of the Berlin drive should have epochs with truth"
    return Probes(model, run.drivable_map(), cfg), [(ep, table.at(ep.t)) for ep in epochs[::8][:4]]


def _hull(fix) -> np.ndarray:
    return np.asarray(fix.hull, dtype=float).reshape(3, 2)[:2]


def test_truth_clocks_only_narrow_and_every_stage_holds_the_truth(berlin):
    probes, picked = berlin
    compared = 0
    for ep, x in picked:
        known = probes.solve(ep, truth=x, q=0)[0]  # stage 1
        free = probes.solve(ep, q=0)[0]  # stage 2
        fix, q, _ = probes.solve(ep)  # stage 3: the positioner's own (p, q)
        assert q is not None and q >= 0
        w = widths(fix, x)
        assert w is None or w["inside"], f"the fix at t = {ep.t:.1f} s misses the truth"
        if known.status == "inconsistent":
            continue  # a bound misses at the truth: then q = 0 need not hold it (the bench counts it)
        wk, wf = widths(known, x), widths(free, x)
        assert wk is not None and wk["inside"], "the truth's own clocks keep the truth"
        assert wf is not None and wf["inside"], "free clocks are a weaker test than the truth's"
        if "timeout" not in (known.status, free.status):  # finished answers: a subset, up to a box
            hk, hf = _hull(known), _hull(free)
            assert np.all(hk[:, 0] >= hf[:, 0] - 1e-6) and np.all(hk[:, 1] <= hf[:, 1] + 1e-6)
            assert wk["disc"] <= wf["disc"] + 1e-6
            compared += 1
    assert compared >= 2, f"only {compared} of {len(picked)} epochs finished both stages"


def test_widths_measure_the_domain():
    class Fix:  # a fix's fields that widths() reads: two 10 m boxes side by side
        status = "ok"
        hull = np.array([0.0, 20.0, 0.0, 10.0, -1.0, 1.0])
        boxes = np.array([[0.0, 10.0, 0.0, 10.0], [10.0, 20.0, 0.0, 10.0]])

    w = widths(Fix(), np.array([15.0, 5.0, 0.0]))
    assert w["inside"] and w["side"] == pytest.approx(20.0)
    assert w["disc"] == pytest.approx(np.sqrt(200.0 / np.pi))
    assert w["radius"] == pytest.approx(10.0)  # from the centre (10, 5) towards the truth: to e = 20
    assert not widths(Fix(), np.array([25.0, 5.0, 0.0]))["inside"]
