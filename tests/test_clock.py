"""The data clock (shared.protocol.clock): one message cannot move a process's time; a clock that
really changed is adopted once no stream runs on the old one; faults are named in alarms."""

from __future__ import annotations

import pytest

from shared.protocol.clock import ClockConfig, DataClock


def feed(clock: DataClock, stream: str, ts, w0: float, rate: float = 1.0):
    """Verdicts of messages at data times ``ts``, each received at wall w0 + (t − ts[0]) / rate."""
    return [clock.check(stream, t, w0 + (t - ts[0]) / rate) for t in ts]


def steady(t0: float, n: int, dt: float = 0.05) -> list[float]:
    return [t0 + dt * k for k in range(n)]


def test_one_message_from_the_future_is_dropped_and_the_stream_goes_on():
    c = DataClock()
    assert all(v.ok for v in feed(c, "odom", steady(100.0, 20), 0.0))
    v = c.check("odom", 1e12, 1.0)
    assert not v.ok and v.kind == "future" and not v.reset
    assert all(v.ok for v in feed(c, "odom", steady(101.0, 100), 1.0))  # the real samples still count
    assert c.now == pytest.approx(101.0 + 0.05 * 99)
    assert "clock_future:odom" in c.alarms(6.0)
    assert c.alarms(100.0) == []  # the alarm clears alarm_s after the last fault
    assert c.resets() == 0


@pytest.mark.parametrize(
    ("stream", "t", "kind"),
    [("odom", 100.5, "repeat"), ("odom", 100.2, "backwards"), ("fix", -25.0, "stale")],
)
def test_repeats_backwards_and_stale_times_are_named(stream, t, kind):
    c = DataClock()
    feed(c, "odom", steady(100.0, 11), 0.0)
    v = c.check(stream, t, 0.6)  # stale: 125.5 s behind the newest accepted time (lag_s 120)
    assert not v.ok and v.kind == kind
    assert f"clock_{kind}:{stream}" in c.alarms(0.6)


def test_a_gap_in_wall_time_allows_the_same_gap_in_data_time():
    """A sensor silent for 10 s comes back 10 s later: not a jump."""
    c = DataClock()
    feed(c, "odom", steady(0.0, 20), 0.0)
    assert c.check("odom", 11.0, 11.0).ok
    # but not one hour later after 10 s
    assert c.check("odom", 3611.0, 21.0).kind == "future"


def test_a_feeder_restarted_at_zero_becomes_the_clock_after_confirm_s():
    cfg = ClockConfig(confirm_s=2.0, confirm_n=3)
    c = DataClock(cfg)
    feed(c, "odom", steady(500.0, 40), 0.0)
    feed(c, "gnss/epoch", [500.0, 500.5, 501.0, 501.5], 0.0, rate=1.0)
    # the feeder restarts: both streams begin again at t = 0, wall 10 s
    odo = feed(c, "odom", steady(0.0, 60), 10.0)
    first_ok = next(i for i, v in enumerate(odo) if v.ok)
    assert all(v.kind == "backwards" or v.kind == "stale" for v in odo[:first_ok])
    assert odo[first_ok].reset and 0.05 * first_ok == pytest.approx(2.0, abs=0.06)
    assert all(v.ok and not v.reset for v in odo[first_ok + 1 :])
    assert c.check("gnss/epoch", 3.0, 13.0).ok  # the other streams follow the new clock
    assert c.resets() == 1 and "clock_reset" in c.alarms(13.0)


def test_one_jumped_stream_does_not_outvote_the_others():
    """Odometry an hour ahead for good while the GNSS stays on the old clock: the odometry stays
    rejected (and named) as long as the GNSS is accepted."""
    c = DataClock()
    feed(c, "odom", steady(0.0, 20), 0.0)
    for k in range(40):  # 20 s: GNSS at 2 Hz on the old clock, odometry at 20 Hz, 1 h ahead
        w = 1.0 + 0.5 * k
        assert c.check("gnss/epoch", 1.0 + 0.5 * k, w).ok
        for j in range(10):
            v = c.check("odom", 3601.0 + 0.5 * k + 0.05 * j, w + 0.05 * j)
            assert not v.ok and not v.reset
    assert c.resets() == 0 and "clock_future:odom" in c.alarms(21.0)


def test_disabled_clock_accepts_everything():
    c = DataClock(ClockConfig(enabled=False))
    assert c.check("odom", 5.0, 0.0).ok and c.check("odom", 1.0, 0.0).ok and c.check("odom", 1e12, 0.0).ok
