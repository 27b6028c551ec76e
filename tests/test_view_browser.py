"""The page of ``setloc view`` in headless Chromium while a stack runs: the domain is drawn on the
map (pixels of its colour inside the canvas), the status shows the live mode, and the page's own
figures (frames drawn per second, latency from the pose's arrival to its draw) are what it got.

In the slower suite (``make test-soak``, which installs Debian's ``chromium``); skips, saying why,
where there is no Chromium. The screenshot is kept in the run folder (and printed)."""

from __future__ import annotations

import json
import shutil
import time
import urllib.request

import matplotlib.image as mpimg
import msgpack
import numpy as np
import pytest

from shared.protocol import keys
from tests.chromium import Chromium, find_chromium
from tests.conftest import ROOT
from tests.test_stack_e2e import V, recorder, start_stack
from tests.test_view import start_view

pytestmark = [
    pytest.mark.soak,
    pytest.mark.skipif(find_chromium() is None, reason="no chromium on PATH (make test-soak installs it)"),
]
BOX_RGB = np.array([0x20, 0x60, 0xFF]) / 255  # the predicted domain's fill (deploy/view_static/view.js)


@pytest.mark.timeout(400)
def test_page_draws_the_live_domain(bus, router, procs, wait_for, tmp_path):
    run_dir = tmp_path / "run"
    arrived: dict[float, float] = {}  # an independent subscriber: the wall time each pose arrived here

    def on_pose(payload: bytes, _key: str, _t: float) -> None:
        arrived[msgpack.unpackb(payload)["t"]] = time.time() * 1e3

    bus.subscribe_raw(keys.stream(V, "pose"), on_pose)
    started = start_stack(procs, bus, "paris-short", speed=1.0, extra=(recorder(run_dir),))
    viewer, http, _ = start_view(procs, "--duration", "200", vehicle=V)
    with Chromium(1200, 800) as browser:
        page = browser.open(f"http://127.0.0.1:{http}/")
        assert wait_for(
            lambda: any(m in page.text("status") for m in ("robust", "predicting")), timeout=90
        ), page.text("status")
        time.sleep(6.0)  # two stats reports of a page drawing the live domain
        status = page.text("status")
        shot = page.screenshot(run_dir / "view.png")
        rect = "document.getElementById('map').getBoundingClientRect()"
        canvas = page.evaluate(f"(r => [r.left, r.top, r.width, r.height])({rect})")
        with urllib.request.urlopen(f"http://127.0.0.1:{http}/stats.json", timeout=10) as r:
            stats = json.load(r)
    procs.stop(started["feeder"])
    assert "Traceback" not in procs.stop(viewer)
    (ROOT / "runs").mkdir(exist_ok=True)
    kept = shutil.copy(shot, ROOT / "runs" / "view-browser.png")
    img = mpimg.imread(shot)[..., :3]
    x, y, w, h = (round(v) for v in canvas)
    area = img[y : y + h, x : x + w]
    box_px = int((np.abs(area - BOX_RGB).max(axis=2) < 0.06).sum())
    (report,) = stats["pages"].values()
    print(
        f"\nstatus: {status}\nscreenshot: {shot} (also {kept}); {box_px} pixels of the domain's colour;"
        f" page: {report['fps']:.1f} frames/s drawn, pose arrival → draw"
        f" p50 {report['latency_ms_p50']:.1f} ms,"
        f" p99 {report['latency_ms_p99']:.1f} ms over {report['latency_n']} frames; server: {stats['frames']}"
        f" frames, conversion p99 {stats['convert_ms_p99']:.2f} ms"
    )
    assert box_px > 50, "no box drawn inside the map"
    assert "robust" in status or "predicting" in status
    assert "HPL" in status and "satellites" in status
    assert 12.0 <= report["fps"] <= 22.0  # the poses come at 20 Hz: it cannot draw more, and keeps up
    assert 0.0 <= report["latency_ms_p50"] <= report["latency_ms_p99"] < 1000.0
    # the latency the page claims (from the pose's arrival at setloc view) is the one an independent
    # subscriber sees (from the pose's arrival here), within the noise of two processes on 2 cores
    independent = np.array([d - arrived[t] for v, t, d in report["draws"] if v == V and t in arrived])
    own = float(np.percentile(independent, 50))
    print(f"independent: pose arrival → draw p50 {own:.1f} ms, p99 {np.percentile(independent, 99):.1f} ms")
    assert independent.size > 100
    assert (
        abs(report["latency_ms_p50"] - own) <= 10.0
        and report["latency_ms_p99"] <= np.percentile(independent, 99) + 20.0
    )
