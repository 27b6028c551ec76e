"""Route and truth: a loop through the street grid, driven in laps, integrated with Eq. (1).

The planned path joins the loop's crossings by straight lines with circular fillets of the turn
radius at each corner. A driver model tracks it: the speed follows the cruise speed, slows down for
turns (lateral acceleration limit) and stops where the scenario says, within acceleration limits;
the yaw rate is the path's curvature times the speed plus a small Frenet feedback, rate-limited so
that it stays smooth. The truth is then integrated with exactly the evolution model of Eq. (1),

    e(k+1) = e(k) + Ts·v(k)·cos ψ(k),  n(k+1) = n(k) + Ts·v(k)·sin ψ(k),  ψ(k+1) = ψ(k) + Ts·ω(k),

so that (v(k), ω(k)) are the true odometry inputs of sample k (no slip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_feeder.scenario import Scenario


@dataclass
class Path:
    """A closed path of straight segments and arcs, evaluated by arc length (one lap)."""

    kinds: list[str]  # "line" | "arc"
    starts: np.ndarray  # arc length at the start of each primitive
    lengths: np.ndarray
    p0: np.ndarray  # (k, 2) start point of each primitive
    h0: np.ndarray  # heading at the start
    curv: np.ndarray  # curvature (0 for lines, ±1/R for arcs)

    @property
    def length(self) -> float:
        return float(self.starts[-1] + self.lengths[-1])

    def _index(self, s: float) -> int:
        return int(np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.kinds) - 1))

    def at(self, s: float) -> tuple[float, float, float, float]:
        """(e, n, heading, curvature) at arc length ``s`` (taken modulo one lap)."""
        s = s % self.length
        i = self._index(s)
        d = s - self.starts[i]
        h, k = self.h0[i], self.curv[i]
        if k == 0.0:
            e, n = self.p0[i] + d * np.array([np.cos(h), np.sin(h)])
            return float(e), float(n), float(h), 0.0
        r = 1.0 / k
        hh = h + k * d
        e = self.p0[i][0] + r * (np.sin(hh) - np.sin(h))
        n = self.p0[i][1] - r * (np.cos(hh) - np.cos(h))
        return float(e), float(n), float(hh), float(k)


def build_path(
    corners: np.ndarray, radius: float, adaptive: bool = False, half_width: float = np.inf
) -> tuple[Path, np.ndarray]:
    """Filleted closed path through ``corners`` (m, 2), and the arc length where each corner's turn starts.

    ``adaptive``: a corner whose fillet of ``radius`` does not fit in half of each of its two segments,
    or would leave the street, gets a smaller radius (a real street's polyline has short segments and
    sharp corners); else that is an error. A fillet of radius r at a turn θ passes r·(1 − cos(θ/2))
    inside the corner's two centre lines: it stays within 0.6 of ``half_width`` of them.
    """
    m = len(corners)
    kinds, lengths, p0, h0, curv, turn_starts = [], [], [], [], [], []
    dirs = np.array([corners[(i + 1) % m] - corners[i] for i in range(m)], dtype=float)
    heads = np.arctan2(dirs[:, 1], dirs[:, 0])
    seg = np.hypot(dirs[:, 0], dirs[:, 1])
    turns = (heads - np.roll(heads, 1) + np.pi) % (2 * np.pi) - np.pi  # turns[i]: the turn at corner i
    if adaptive and (np.abs(turns) > np.radians(170.0)).any():
        raise ValueError(f"the route turns back on itself at corner {int(np.argmax(np.abs(turns)))}")
    radii = np.full(m, float(radius))
    if adaptive:
        room = 0.5 * np.minimum(seg, np.roll(seg, 1))  # half of the shorter segment next to corner i
        fit = room / np.maximum(np.tan(np.abs(turns) / 2.0), 1e-12)
        stay = 0.6 * half_width / np.maximum(1.0 - np.cos(turns / 2.0), 1e-12)
        radii = np.minimum(radii, np.minimum(fit, stay))
    # start on the first segment, just after the first corner's fillet
    for i in range(m):
        j = (i + 1) % m
        turn, prev_turn = turns[j], turns[i]
        d_in = radii[i] * np.tan(abs(prev_turn) / 2.0)
        d_out = radii[j] * np.tan(abs(turn) / 2.0)
        seg_len = float(seg[i])
        if d_in + d_out > seg_len:
            raise ValueError(f"segment {i} is too short for the turn radius {radius} m")
        unit = dirs[i] / seg_len
        start = corners[i] + d_in * unit
        kinds.append("line")
        p0.append(start)
        h0.append(heads[i])
        curv.append(0.0)
        lengths.append(seg_len - d_in - d_out)
        turn_starts.append(sum(lengths))  # the turn at corner j starts here
        if abs(turn) > 1e-9:
            kinds.append("arc")
            p0.append(corners[j] - d_out * unit)
            h0.append(heads[i])
            curv.append(np.sign(turn) / radii[j])
            lengths.append(radii[j] * abs(turn))
    lengths_a = np.array(lengths)
    starts = np.concatenate([[0.0], np.cumsum(lengths_a)[:-1]])
    return Path(kinds, starts, lengths_a, np.array(p0), np.array(h0), np.array(curv)), np.array(turn_starts)


@dataclass
class TruthTrack:
    """True trajectory at the odometry rate; ``v[k]``, ``w[k]`` drive sample k to sample k + 1 (Eq. 1)."""

    t: np.ndarray
    e: np.ndarray
    n: np.ndarray
    u: np.ndarray
    psi: np.ndarray  # unwrapped heading (rad, east = 0, counter-clockwise)
    v: np.ndarray
    w: np.ndarray
    lap_length: float


def simplify_corners(
    points: np.ndarray, min_turn_deg: float = 2.0, min_gap_m: float = 0.5, max_offset_m: float = 0.25
) -> np.ndarray:
    """A closed polyline without repeated points, points closer than ``min_gap_m`` to the one kept
    before, and points where it turns by less than ``min_turn_deg`` while lying within
    ``max_offset_m`` of the line joining its neighbours (so that the path stays on its street)."""
    pts = [np.asarray(p, dtype=float) for p in points]
    keep = [pts[0]]
    for p in pts[1:]:
        if np.hypot(*(p - keep[-1])) >= min_gap_m:
            keep.append(p)
    if len(keep) > 1 and np.hypot(*(keep[-1] - keep[0])) < min_gap_m:
        keep.pop()
    changed = True
    while changed and len(keep) > 3:
        changed = False
        for i in range(len(keep)):
            a, b, c = keep[i - 1], keep[i], keep[(i + 1) % len(keep)]
            h1, h2 = np.arctan2(*(b - a)[::-1]), np.arctan2(*(c - b)[::-1])
            chord = c - a
            offset = abs(chord[0] * (b - a)[1] - chord[1] * (b - a)[0]) / max(np.hypot(*chord), 1e-12)
            if (
                abs((h2 - h1 + np.pi) % (2 * np.pi) - np.pi) < np.radians(min_turn_deg)
                and offset < max_offset_m
            ):
                del keep[i]
                changed = True
                break
    return np.array(keep)


def route_corners(scn: Scenario, city=None) -> tuple[np.ndarray, float | None]:
    """The loop's corners (m, 2) and, where their fillets adapt, the narrowest half width of the
    streets driven: grid crossings (None), or the points of the OSM nodes of the route (``osm_nodes``,
    or the shortest paths joining ``osm_via``)."""
    rc, cc = scn.route, scn.city
    if rc.loop is not None:
        assert cc.grid_e is not None and cc.grid_n is not None
        return np.array([[cc.grid_e[i], cc.grid_n[j]] for i, j in rc.loop], dtype=float), None
    net = city.network if city is not None else None
    if net is None:
        raise ValueError("an OSM route needs the city built from its OSM file")
    if rc.osm_nodes is not None:
        nodes = list(rc.osm_nodes)
        net.check_path([*nodes, nodes[0]])
    else:
        via = list(rc.osm_via)  # type: ignore[arg-type]
        nodes = []
        for a, b in zip(via, [*via[1:], via[0]], strict=True):
            nodes += net.shortest_path(a, b)[:-1]
    on_route = set(nodes)
    half = min(r.width_m for r in net.roads if on_route.intersection(r.nodes)) / 2.0
    return simplify_corners(np.array([net.nodes[n] for n in nodes])), half


def drive(scn: Scenario, height=None, city=None) -> TruthTrack:
    """Simulate the driver along the scenario's loop; ``height(e, n)`` gives the antenna height."""
    rc = scn.route
    corners, half_width = route_corners(scn, city)
    path, turn_starts = build_path(corners, rc.turn_radius, half_width is not None, half_width or np.inf)
    lap = path.length
    ts = 1.0 / scn.odometry.rate_hz
    # speed constraints along the whole drive: turns (v ≤ √(a_lat·r) over each arc) and stops (v = 0)
    arcs = [
        (path.starts[i], path.starts[i] + path.lengths[i], abs(path.curv[i]))
        for i, k in enumerate(path.kinds)
        if k == "arc"
    ]
    arc_spans = [
        (a + lap * L, b + lap * L, min(rc.cruise_speed, float(np.sqrt(rc.turn_lateral_accel / k))))
        for L in range(rc.laps)
        for a, b, k in arcs
    ]
    stops = []
    for L in range(rc.laps):
        for idx, dwell in rc.stops:
            # corner idx of the loop; its turn starts at turn_starts[idx - 1] (the segment before it)
            s_stop = turn_starts[(idx - 1) % len(corners)] - 2.0 + lap * L
            if s_stop > 0:
                stops.append([s_stop, dwell])
    s_end = lap * rc.laps
    stops.append([s_end, np.inf])
    stops.sort()

    e, n, psi, _ = path.at(0.0)
    s_ref, v, w = 0.0, 0.0, 0.0
    out = {k: [] for k in ("t", "e", "n", "psi", "v", "w")}
    k_psi, k_y = 0.6, 0.09
    t, dwell_left, stop_i = 0.0, None, 0
    t_max = rc.duration_s if rc.duration_s is not None else 24 * 3600.0
    while t <= t_max + 1e-9:
        # speed: the tightest of cruise, the coming turns and the next stop, within accel limits
        v_allow = rc.cruise_speed
        for a, b, v_turn in arc_spans:
            if a - 60.0 < s_ref < b:
                v_allow = min(
                    v_allow, v_turn if s_ref >= a else np.sqrt(v_turn**2 + 2 * rc.decel * (a - s_ref))
                )
        if stop_i < len(stops):
            s_stop, dwell = stops[stop_i]
            gap = s_stop - s_ref
            if dwell_left is None and gap < 0.3 and v < 0.3:
                dwell_left = dwell
            if dwell_left is not None:
                v_allow = 0.0
                if v == 0.0:
                    dwell_left -= ts
                    if dwell_left <= 0.0:
                        dwell_left, stop_i = None, stop_i + 1
            else:
                v_allow = min(v_allow, np.sqrt(max(0.0, 2 * rc.decel * max(gap, 0.0))))
        v_next = float(np.clip(v_allow, v - rc.decel * ts, v + rc.accel * ts))
        v_next = max(v_next, 0.0)
        if v_next < 0.02 and v_allow == 0.0:
            v_next = 0.0
        # yaw rate: curvature feed-forward plus Frenet feedback, rate-limited
        pe, pn, ph, pk = path.at(s_ref)
        normal = np.array([-np.sin(ph), np.cos(ph)])
        e_y = float(np.dot([e - pe, n - pn], normal))
        dpsi = float(np.sin(psi - ph))
        w_cmd = v_next * (pk - k_y * e_y - k_psi * dpsi)
        w_next = float(np.clip(w_cmd, w - rc.max_yaw_accel * ts, w + rc.max_yaw_accel * ts))
        v, w = v_next, w_next
        for key, val in (("t", t), ("e", e), ("n", n), ("psi", psi), ("v", v), ("w", w)):
            out[key].append(val)
        if dwell_left is not None and np.isinf(dwell_left) and v == 0.0:  # the end of the drive
            break
        # Eq. (1)
        e, n, psi = e + ts * v * np.cos(psi), n + ts * v * np.sin(psi), psi + ts * w
        # progress along the path: project the new position onto the path near s_ref
        s_ref += ts * v * np.cos(psi - ph)
        for _ in range(2):
            pe, pn, ph, _ = path.at(s_ref)
            s_ref += float(np.dot([e - pe, n - pn], [np.cos(ph), np.sin(ph)]))
        t += ts
    arr = {k: np.array(v_) for k, v_ in out.items()}
    u = height(arr["e"], arr["n"]) if height is not None else np.zeros_like(arr["e"])
    return TruthTrack(arr["t"], arr["e"], arr["n"], u, arr["psi"], arr["v"], arr["w"], lap)
