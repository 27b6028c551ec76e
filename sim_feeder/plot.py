"""A picture of a simulated run: the map (streets, buildings by height, route) and a sky plot."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import PatchCollection
from matplotlib.patches import Polygon as PolygonPatch

from sim_feeder.constellation import Constellation
from sim_feeder.generate import SimRun


def plot_run(run: SimRun, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(15, 7))
    ax = fig.add_subplot(1, 2, 1)
    fp = run.city.footprint
    for poly in getattr(fp, "geoms", [fp]):
        x, y = poly.exterior.xy
        ax.fill(x, y, color="#d9d9d9", zorder=0)
        for ring in poly.interiors:
            xi, yi = ring.xy
            ax.fill(xi, yi, color="white", zorder=0)
    tops = np.array([top for _, top in run.city.footprints])
    patches = [PolygonPatch(np.asarray(fp.exterior.coords)) for fp, _ in run.city.footprints]
    pc = PatchCollection(patches, cmap="copper_r", edgecolor="white", linewidth=0.4, zorder=1)
    pc.set_array(tops)
    ax.add_collection(pc)
    fig.colorbar(pc, ax=ax, shrink=0.7, label="building top (m)")
    tr = run.track
    ax.plot(tr.e, tr.n, color="tab:blue", lw=1.2, zorder=2, label="route (truth)")
    n_use = run.sats_in_use()
    step = round(run.scenario.odometry.rate_hz / run.scenario.gnss.rate_hz)
    sc = ax.scatter(
        tr.e[::step], tr.n[::step], c=np.minimum(n_use, 5), cmap="RdYlGn", vmin=0, vmax=5, s=6, zorder=3
    )
    fig.colorbar(sc, ax=ax, shrink=0.7, label="satellites in use (C/N0 ≥ 35)")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    hist = run.histogram()
    ax.set_title(
        f"{run.scenario.name}: map {run.city.map_id}, {run.duration_s:.0f} s\n"
        f"epochs with < 4 satellites: {100 * (n_use < 4).mean():.0f}%, "
        f"with ≤ 2: {100 * (n_use <= 2).mean():.0f}%"
    )
    ax.legend(loc="upper right")
    # sky plot seen from the start of the route
    sky = fig.add_subplot(1, 2, 2, projection="polar")
    sky.set_theta_zero_location("N")
    sky.set_theta_direction(-1)
    const = Constellation(run.scenario.constellation, run.scenario.city.origin)
    times = np.linspace(0.0, run.duration_s, 60)
    for j, prn in enumerate(const.prns):
        el, az = [], []
        for t in times:
            e_, a_ = const.elevation_azimuth(const.enu(t)[j : j + 1])
            el.append(e_[0])
            az.append(a_[0])
        el, az = np.array(el), np.array(az)
        up = el > 0
        if not up.any():
            continue
        (line,) = sky.plot(az[up], 90 - np.degrees(el[up]), lw=1.5)
        sky.plot(az[up][-1:], 90 - np.degrees(el[up][-1:]), "o", color=line.get_color(), ms=4)
        sky.annotate(prn, (az[up][-1], 90 - np.degrees(el[up][-1])), fontsize=8)
    sky.set_rlim(0, 90)
    sky.set_yticks([30, 60], labels=["el 60°", "el 30°"])
    sky.set_title("sky plot over the run (azimuth from north; dot: end of the run)")
    fig.text(
        0.5,
        0.02,
        "epochs by satellites in use: " + ", ".join(f"{k}: {v}" for k, v in hist.items()),
        ha="center",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
