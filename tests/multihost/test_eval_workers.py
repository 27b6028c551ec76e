"""``setloc eval --workers N``: the offline pipeline with its rounds on N SIVIA worker processes over
a private router, as the live pool serves them (the slower suite: worker processes start and compile)."""

from __future__ import annotations

import json

import pytest

from shared.protocol.messages import PoseDomain
from shared.protocol.runlog import read_run
from tests.conftest import setloc_cli

pytestmark = pytest.mark.multihost


def test_eval_rounds_on_the_worker_pool(tmp_path):
    out = tmp_path / "ev"
    res = setloc_cli(
        "eval", "--scenario", "paris-short", "--q", "1", "--workers", "2",
        "--out", str(out), "--quiet", timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    rounds = [m for _, m in read_run(out).stream("pose/robust") if isinstance(m, PoseDomain)]
    on_pool = sum(m.workers_used > 0 for m in rounds)
    print(f"\n{len(rounds)} rounds, {on_pool} on the worker pool")
    assert len(rounds) > 50 and on_pool >= 0.6 * len(rounds)
    assert json.loads((out / "run.json").read_text())["settings"]["workers"] == 2
    s = json.loads((out / "summary.json").read_text())["smhf_q1"]
    assert s["availability"] == 1.0 and s["misses"] <= s["misses_allowed_at_risk"]
