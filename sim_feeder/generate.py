"""One simulated run from a scenario: city, truth, GNSS epochs, odometry, in time order."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from shared.map.drivable import DrivableMap
from shared.protocol.messages import GnssEpoch, MapData, Message, Odometry, Truth
from sim_feeder.city import City, build_city
from sim_feeder.route import TruthTrack, drive
from sim_feeder.scenario import Scenario, ScenarioError
from sim_feeder.sensors import GnssDiagnostics, sats_in_use, simulate_gnss, simulate_odometry, truth_messages


def city_map_data(scn: Scenario, city: City) -> MapData:
    """A scenario's city as the bus serves it: meshes (PLY) and the geodetic origin of its frame."""
    return MapData(
        t=0.0,
        map_id=city.map_id,
        origin=list(scn.city.origin),
        drivable_ply=city.drivable_ply,
        buildings_ply=city.buildings_ply,
        roads=city.published_segments,
    )


@dataclass
class SimRun:
    scenario: Scenario
    city: City
    track: TruthTrack
    epochs: list[GnssEpoch]
    odometry: list[Odometry]
    truth: list[Truth]
    diagnostics: GnssDiagnostics

    @property
    def duration_s(self) -> float:
        return float(self.track.t[-1])

    def sats_in_use(self) -> np.ndarray:
        return sats_in_use(self.epochs)

    def histogram(self) -> dict[int, int]:
        """Epochs per number of satellites in use (C/N0 ≥ 35 dB-Hz)."""
        counts = np.bincount(self.sats_in_use())
        return {i: int(c) for i, c in enumerate(counts)}

    def drivable_map(self) -> DrivableMap:
        return DrivableMap.from_mesh(self.city.drivable, self.city.map_id)

    def odometry_bounds(self) -> dict[str, float]:
        return self.scenario.odometry.bounds()

    def map_data(self) -> MapData:
        return city_map_data(self.scenario, self.city)

    def events(self) -> Iterator[tuple[float, str, Message]]:
        """(t, stream, message) in publication order: at each odometry time, odometry, truth, then GNSS.
        The odometry samples of the scenario's ``[odometry] gaps`` are left out."""
        step = round(self.scenario.odometry.rate_hz / self.scenario.gnss.rate_hz)
        gaps = self.scenario.odometry.gaps
        for k, (odo, tru) in enumerate(zip(self.odometry, self.truth, strict=True)):
            if not any(a <= odo.t < b for a, b in gaps):
                yield odo.t, "odom", odo
            yield tru.t, "truth", tru
            if k % step == 0:
                ep = self.epochs[k // step]
                yield ep.t, "gnss/epoch", ep


def build_world(scn: Scenario) -> tuple[City, TruthTrack]:
    """A scenario's city and true trajectory; a city or route that cannot be built (an OSM node off
    the roads, a one-way street driven the wrong way, a turn too tight) is a :class:`ScenarioError`."""
    try:
        city = build_city(scn.city, scn.seed)
        track = drive(scn, city.height, city)
    except ScenarioError:
        raise
    except ValueError as err:
        raise ScenarioError(f"scenario {scn.name!r}: {err}") from None
    off = ~np.isfinite(track.u)  # the height comes from the true drivable space: NaN off it
    if off.any():
        k = int(np.argmax(off))
        raise ScenarioError(
            f"scenario {scn.name!r}: the route leaves the drivable space at t = {track.t[k]:.2f} s "
            f"(e {track.e[k]:.1f} m, n {track.n[k]:.1f} m): a larger turn radius, or other route nodes"
        )
    return city, track


def simulate(scn: Scenario) -> SimRun:
    """Generate everything a scenario describes (deterministic: the scenario's seed fixes it all)."""
    city, track = build_world(scn)
    rng = np.random.default_rng([scn.seed, 1])
    epochs, diag = simulate_gnss(scn, city, track, rng)
    odometry = simulate_odometry(scn, track, np.random.default_rng([scn.seed, 2]))
    return SimRun(scn, city, track, epochs, odometry, truth_messages(track), diag)
