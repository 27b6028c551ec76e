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


def build_path(corners: np.ndarray, radius: float) -> tuple[Path, np.ndarray]:
    """Filleted closed path through ``corners`` (m, 2), and the arc length where each corner's turn starts."""
    m = len(corners)
    kinds, lengths, p0, h0, curv, turn_starts = [], [], [], [], [], []
    dirs = np.array([corners[(i + 1) % m] - corners[i] for i in range(m)], dtype=float)
    heads = np.arctan2(dirs[:, 1], dirs[:, 0])
    # start on the first segment, just after the first corner's fillet
    for i in range(m):
        j = (i + 1) % m
        turn = (heads[j] - heads[i] + np.pi) % (2 * np.pi) - np.pi  # turn at corner j
        prev_turn = (heads[i] - heads[i - 1] + np.pi) % (2 * np.pi) - np.pi  # turn at corner i
        d_in = radius * np.tan(abs(prev_turn) / 2.0)
        d_out = radius * np.tan(abs(turn) / 2.0)
        seg_len = float(np.hypot(*dirs[i]))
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
            curv.append(np.sign(turn) / radius)
            lengths.append(radius * abs(turn))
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


def drive(scn: Scenario, height=None) -> TruthTrack:
    """Simulate the driver along the scenario's loop; ``height(e, n)`` gives the antenna height."""
    rc, cc = scn.route, scn.city
    corners = np.array([[cc.grid_e[i], cc.grid_n[j]] for i, j in rc.loop], dtype=float)
    path, turn_starts = build_path(corners, rc.turn_radius)
    lap = path.length
    ts = 1.0 / scn.odometry.rate_hz
    v_turn = min(rc.cruise_speed, float(np.sqrt(rc.turn_lateral_accel * rc.turn_radius)))
    # speed constraints along the whole drive: turns (v ≤ v_turn over each arc) and stops (v = 0)
    arcs = [
        (path.starts[i], path.starts[i] + path.lengths[i]) for i, k in enumerate(path.kinds) if k == "arc"
    ]
    arc_spans = [(a + lap * L, b + lap * L) for L in range(rc.laps) for a, b in arcs]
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
        for a, b in arc_spans:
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
