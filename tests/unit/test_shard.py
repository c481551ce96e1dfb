"""Shards split a fleet by rendezvous hashing: every shard agrees on each sensor's owner from
the live set alone, the shares are near even, and when a shard goes away only its sensors
move (and come back with it)."""

from __future__ import annotations

import pytest

from microforce.bus.errors import ConfigError
from microforce.estimate.shard import Shard, owner, parse_shard

pytestmark = pytest.mark.unit
FLEET = [f"cantilever-{i:03d}" for i in range(300)]


def test_every_sensor_has_exactly_one_owner_and_the_shares_are_near_even() -> None:
    shards = [Shard(i, 3) for i in range(3)]
    for shard in shards:
        shard.set_live({0, 1, 2})
    counts = [sum(shard.owns(s) for s in FLEET) for shard in shards]
    assert sum(counts) == len(FLEET)
    assert all(abs(c - 100) <= 25 for c in counts), counts
    for sensor in FLEET:
        assert sum(shard.owns(sensor) for shard in shards) == 1


def test_when_a_shard_goes_only_its_sensors_move_and_they_come_back_with_it() -> None:
    before = {s: owner(s, {0, 1, 2}) for s in FLEET}
    after = {s: owner(s, {0, 2}) for s in FLEET}
    moved = [s for s in FLEET if before[s] != after[s]]
    assert moved and all(before[s] == 1 for s in moved)
    assert all(after[s] in (0, 2) for s in moved)
    shard0 = Shard(0, 3, live={0, 1, 2})
    for sensor in FLEET:
        shard0.owns(sensor)
    gained, lost = shard0.set_live({0, 2})
    assert not lost and set(gained) == {s for s in moved if after[s] == 0}
    gained_back, lost_back = shard0.set_live({0, 1, 2})
    assert not gained_back and set(lost_back) == set(gained)
    assert shard0.set_live({0, 1, 2}) == ([], [])


def test_a_shard_always_counts_itself_and_the_flag_is_checked() -> None:
    alone = Shard(1, 2)
    alone.set_live(set())
    assert all(alone.owns(s) for s in FLEET[:20])
    assert parse_shard("1/4") == (1, 4)
    for bad in ("1", "4/4", "-1/2", "a/b", "0/0", "0/65"):
        with pytest.raises(ConfigError, match="--shard"):
            parse_shard(bad)


def test_the_bench_sensors_split_over_two_shards_as_a_fleet_does() -> None:
    from microforce.estimate.bench import STEPS, trial_sensor

    for n in [s for s in STEPS if s >= 50]:
        ones = sum(owner(trial_sensor(i), {0, 1}) == 1 for i in range(n))
        assert max(ones, n - ones) / n < 0.535, (n, ones)  # 50-53 %


def test_a_bench_trial_fills_the_lag_window_after_its_warm_up() -> None:
    from microforce.estimate.bench import FRAME, LAG_WINDOW, WARMUP_S, _trial_seconds

    frames_per_s = 1 / (FRAME * 4e-5)
    for sensors, fewest in ((25, 25), (45, 20), (20, 9), (100, 47), (300, 300)):
        seconds = _trial_seconds(4.0, sensors, fewest)
        assert seconds >= 4.0
        assert (seconds - WARMUP_S) * fewest * frames_per_s >= LAG_WINDOW * 0.99
    assert _trial_seconds(4.0, 1, 1) == 4.0  # the one-sensor latency trial
