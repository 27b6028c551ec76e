"""Scenario files: one TOML file fixes a whole simulated run; its seed makes it repeatable.

Every model forbids unknown keys, so a misspelt key is an error that names it. Each error model
states, next to its parameters, the **bounds an estimator should assume** (``bounds()``); the
simulator guarantees that every sample it produces lies inside them (the noises are bounded).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.protocol.config import explain, merge_tree

SCENARIOS_DIR = Path(__file__).with_name("scenarios")

Pos = Annotated[float, Field(gt=0.0)]
NonNeg = Annotated[float, Field(ge=0.0)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _intervals(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    for a, b in spans:
        if not 0.0 <= a < b:
            raise ValueError(f"[{a}, {b}] is not a time interval (0 ≤ start < end, s)")
    return sorted(spans)


Spans = Annotated[list[tuple[float, float]], AfterValidator(_intervals)]


class CityConfig(_Section):
    """A street grid (streets along the lines ``e = grid_e[i]`` and ``n = grid_n[j]``), or the streets
    and buildings of an OpenStreetMap extract (``osm``: a file name, see :func:`resolve_osm`)."""

    # lat °, lon °, h m; default: Paris for a grid, the extract's centre (h = 0) for an OSM city
    origin: Annotated[list[float], Field(min_length=3, max_length=3)] | None = None
    grid_e: Annotated[list[float], Field(min_length=2)] | None = None
    grid_n: Annotated[list[float], Field(min_length=2)] | None = None
    # the width of each street along e = const, and along n = const (m)
    width_e: Annotated[list[Pos], Field(min_length=2)] | None = None
    width_n: Annotated[list[Pos], Field(min_length=2)] | None = None
    osm: str | None = None  # an OpenStreetMap XML extract (.osm or .osm.bz2)
    osm_bbox: tuple[float, float, float, float] | None = None  # min lon, min lat, max lon, max lat
    slope: tuple[float, float] = (0.0, 0.0)  # an OSM city's terrain: u = slope_e·e + slope_n·n (m/m)
    # road segments (ids as in the map's roads) that exist but the map lacks: a street newly built
    unmapped: list[str] = []
    margin: Pos = 40.0  # how far streets run past the outermost crossings (m)
    sidewalk: NonNeg = 2.0  # setback of building fronts from the carriageway (m)
    building_height: tuple[Pos, Pos] = (12.0, 40.0)  # drawn where a map gives no height
    building_frontage: tuple[Pos, Pos] = (12.0, 30.0)
    relief_m: NonNeg = 3.0  # amplitude of the gentle terrain relief (grid)
    relief_wavelength_m: Pos = 600.0
    antenna_height: NonNeg = 1.9  # the drivable mesh is at antenna height above the road
    segment_m: Pos = 8.0  # densification of the street outline before triangulation

    @model_validator(mode="after")
    def _check(self) -> CityConfig:
        grid = (self.grid_e, self.grid_n, self.width_e, self.width_n)
        if self.osm is not None:
            if any(g is not None for g in grid):
                raise ValueError(
                    "a city is either a grid (grid_e, grid_n, width_e, width_n) or osm, not both"
                )
            return self
        if any(g is None for g in grid):
            raise ValueError("a grid city needs grid_e, grid_n, width_e and width_n (or give osm)")
        if self.origin is None:
            self.origin = [48.8448, 2.3894, 35.0]
        if len(self.width_e) != len(self.grid_e) or len(self.width_n) != len(self.grid_n):  # type: ignore[arg-type]
            raise ValueError("one street width per grid line")
        if sorted(self.grid_e) != self.grid_e or sorted(self.grid_n) != self.grid_n:  # type: ignore[type-var]
            raise ValueError("grid lines must be increasing")
        return self


class RouteConfig(_Section):
    """A loop driven ``laps`` times with stops: through grid crossings (``loop``), or in an OSM city
    along OSM nodes (``osm_nodes``, each next to the one before along a road; the loop closes back to
    the first) or along the shortest drivable paths between them (``osm_via``)."""

    loop: Annotated[list[tuple[int, int]], Field(min_length=3)] | None = None  # (i, j) into grid_e, grid_n
    osm_nodes: Annotated[list[int], Field(min_length=3)] | None = None
    osm_via: Annotated[list[int], Field(min_length=2)] | None = None
    laps: Annotated[int, Field(ge=1)] = 3
    cruise_speed: Pos = 6.0
    turn_radius: Pos = 8.0
    turn_lateral_accel: Pos = 1.2
    accel: Pos = 1.0
    decel: Pos = 1.5
    max_yaw_accel: Pos = 1.0  # rad/s², keeps the yaw rate smooth
    stops: list[tuple[int, float]] = []  # (index of the loop crossing to stop before, seconds)
    duration_s: Pos | None = None  # cut the run here (e.g. the first 60 s)


class ConstellationConfig(_Section):
    """Walker-like GPS constellation: planes × per_plane satellites on circular orbits."""

    planes: Annotated[int, Field(ge=1)] = 6
    per_plane: Annotated[int, Field(ge=1)] = 4
    phasing: Annotated[int, Field(ge=0)] = 1
    radius_m: Pos = 26_560_000.0
    inclination_deg: float = 55.0
    period_s: Pos = 43_082.0
    t0_s: float = 0.0  # orbit time of the scenario's start (chooses the sky geometry)
    elevation_mask_deg: float = 5.0


class GnssConfig(_Section):
    rate_hz: Pos = 2.0
    cn0_zenith: float = 50.0  # line of sight: cn0 = cn0_horizon + (cn0_zenith − cn0_horizon)·sin(el)
    cn0_horizon: float = 38.0
    cn0_noise: NonNeg = 1.5  # bounded (±2σ) noise on C/N0, dB
    cn0_track: float = 25.0  # weaker signals are not tracked (not published)
    nlos_probability: Annotated[float, Field(ge=0.0, le=1.0)] = 0.5  # a blocked signal comes in reflected
    nlos_cell_m: Pos = 15.0  # reflections depend on where the antenna is: one draw per cell
    nlos_bias_m: tuple[NonNeg, NonNeg] = (10.0, 70.0)
    nlos_cn0_loss: tuple[NonNeg, NonNeg] = (4.0, 16.0)
    sigma_at_45: Pos = 0.6  # white noise σ at 45 dB-Hz; σ = sigma_at_45·10^((45 − cn0)/20)
    gm_sigma_m: NonNeg = 1.0  # first-order Gauss-Markov part
    gm_tau_s: Pos = 60.0
    clock_bias_m: tuple[float, float] = (-3.0e4, 3.0e4)  # initial receiver clock bias (c·dt), uniform
    clock_drift_mps: tuple[float, float] = (-1.0, 1.0)
    clock_walk_mps: NonNeg = 0.02  # random walk of the bias, m/√s
    outages: Spans = []  # [start, end) s: no satellite tracked (a tunnel); the epochs come, empty


class OdometryConfig(_Section):
    """Odometry errors, all bounded: the stated bounds hold for every sample."""

    rate_hz: Pos = 20.0
    speed_scale_max: Annotated[float, Field(ge=0.0, lt=0.5)] = 0.01  # constant scale-factor error
    speed_noise_max: NonNeg = 0.03  # m/s, uniform noise
    gyro_bias_max: NonNeg = 0.002  # rad/s, constant bias
    gyro_noise_max: NonNeg = 0.002  # rad/s, uniform noise
    gaps: Spans = []  # [start, end) s: no odometry sample published (a sensor or its link down)

    def bounds(self) -> dict[str, float]:
        """Bounds an estimator should assume.

        ``|v − v_meas| ≤ dv_rel·|v_meas| + dv_abs`` and ``|ω − ω_meas| ≤ dw``.

        With ``v_meas = v·(1 + s) + n``, ``|s| ≤ s_max``, ``|n| ≤ n_max``:
        ``|v − v_meas| = |s·v_meas + n| / (1 + s) ≤ (s_max·|v_meas| + n_max) / (1 − s_max)``.
        """
        s = self.speed_scale_max
        return {
            "dv_rel": s / (1.0 - s),
            "dv_abs": self.speed_noise_max / (1.0 - s),
            "dw": self.gyro_bias_max + self.gyro_noise_max,
        }


class Scenario(_Section):
    name: str
    description: str = ""
    seed: int = 0
    vehicle: str = "car1"
    city: CityConfig
    route: RouteConfig
    constellation: ConstellationConfig = ConstellationConfig()
    gnss: GnssConfig = GnssConfig()
    odometry: OdometryConfig = OdometryConfig()

    @model_validator(mode="after")
    def _check(self) -> Scenario:
        rc = self.route
        given = [k for k in ("loop", "osm_nodes", "osm_via") if getattr(rc, k) is not None]
        if len(given) != 1:
            raise ValueError("route: give exactly one of loop (grid), osm_nodes or osm_via (OSM city)")
        if (self.city.osm is None) != (rc.loop is not None):
            raise ValueError("route.loop is for a grid city, route.osm_nodes / osm_via for an OSM city")
        if rc.loop is not None:
            self._check_grid_loop()
        rate_ratio = self.odometry.rate_hz / self.gnss.rate_hz
        if abs(rate_ratio - round(rate_ratio)) > 1e-9:
            raise ValueError("the odometry rate must be a multiple of the GNSS rate")
        return self

    def _check_grid_loop(self) -> None:
        assert self.route.loop is not None and self.city.grid_e is not None and self.city.grid_n is not None
        ne, nn = len(self.city.grid_e), len(self.city.grid_n)
        for i, j in self.route.loop:
            if not (0 <= i < ne and 0 <= j < nn):
                raise ValueError(f"route.loop crossing ({i}, {j}) is outside the grid")
        for a, b in zip(self.route.loop, self.route.loop[1:] + self.route.loop[:1], strict=True):
            if a[0] != b[0] and a[1] != b[1]:
                raise ValueError(f"route.loop {a} → {b} is not along one street")
            if a == b:
                raise ValueError(f"route.loop repeats crossing {a}")


class ScenarioError(ValueError):
    """A scenario that cannot be found, read or validated; the message names the key at fault."""


OSM_PATH_ENV = "SETLOC_OSM_PATH"


def resolve_osm(name: str, base: Path | None = None) -> Path:
    """An OSM file named by a scenario: an existing path (absolute, or relative to ``base``, the
    scenario's folder, or the working directory), else the first match in the folders of
    ``$SETLOC_OSM_PATH`` (``:``-separated). No OSM data ships with setloc."""
    p = Path(name).expanduser()
    candidates = [p] if p.is_absolute() else [*([base / p] if base else []), p]
    candidates += [Path(d) / p for d in os.environ.get(OSM_PATH_ENV, "").split(os.pathsep) if d]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise ScenarioError(
        f"OSM file {name!r} not found (looked in: {', '.join(str(c.parent) for c in candidates)}); "
        f"give its path, or set {OSM_PATH_ENV} to the folder that holds it"
    )


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A scenario by built-in name (``paris-loop``, ``paris-short``) or from a TOML file path.

    A file may say ``extends = "<built-in name>"`` and override some keys.
    """
    path = Path(name_or_path)
    if not path.exists():
        candidate = SCENARIOS_DIR / f"{name_or_path}.toml"
        if not candidate.exists():
            raise ScenarioError(
                f"unknown scenario {name_or_path!r}; built-in: {', '.join(builtin_scenarios())}"
            )
        path = candidate
    try:
        tree = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    base = tree.pop("extends", None)
    if base is not None:
        parent = load_scenario(base).model_dump()
        tree = merge_tree(parent, tree)
    try:
        scn = Scenario.model_validate(tree)
    except ValidationError as err:
        raise ScenarioError(f"{path}: invalid scenario:\n{explain(err)}") from None
    if scn.city.osm is not None:
        _place_osm_city(scn, path.parent)
    return scn


def _place_osm_city(scn: Scenario, base: Path) -> None:
    """Resolve an OSM city's file to an absolute path, and its frame's origin (default: the centre of
    its bbox, or of the file's bounds)."""
    from sim_feeder.osm import OsmError, file_bounds

    c = scn.city
    assert c.osm is not None
    c.osm = str(resolve_osm(c.osm, base))
    if c.origin is None:
        try:
            b = c.osm_bbox or file_bounds(c.osm)
        except OsmError as err:
            raise ScenarioError(str(err)) from None
        if b is None:
            raise ScenarioError(f"{c.osm}: no <bounds> in the file: give [city] origin or osm_bbox")
        c.origin = [(b[1] + b[3]) / 2.0, (b[0] + b[2]) / 2.0, 0.0]
