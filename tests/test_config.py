"""Typed configuration: defaults, file < environment < flags, and clear errors naming the key."""

from __future__ import annotations

import pytest

from gcs.config import Config, describe, load_config
from gcs.errors import ConfigError


def test_defaults_fit_small_uavs() -> None:
    cfg = load_config()
    assert cfg == Config()
    assert cfg.station.lat_deg is None  # auto origin
    assert 0 < cfg.detection.horizontal_separation_m <= 500
    assert cfg.detection.confirm_cycles >= 1


def test_file_then_environment_then_flags() -> None:
    text = "[detection]\nlookahead_s = 90\ncycle_s = 2.0\nconfirm_cycles = 4\n"
    env = {"GCS_DETECTION_LOOKAHEAD_S": "45", "GCS_DETECTION_CYCLE_S": "0.5", "HOME": "/root"}
    cfg = load_config(text, env, ["detection.cycle_s=0.25"])
    assert cfg.detection.confirm_cycles == 4  # file
    assert cfg.detection.lookahead_s == 45.0  # environment beats file
    assert cfg.detection.cycle_s == 0.25  # flag beats environment


def test_station_aliases_and_auto() -> None:
    cfg = load_config("[station]\nlat = 47.5\nlon = 8.5\nalt_m = 400\n")
    assert (cfg.station.lat_deg, cfg.station.lon_deg, cfg.station.alt_m) == (47.5, 8.5, 400.0)
    assert load_config(overrides=["station.lat_deg=auto", "station.lon_deg=auto"]).station.lat_deg is None


@pytest.mark.parametrize(("text", "env", "flags", "key"), [
    ("[detection]\nlookahed_s = 3\n", {}, [], "detection.lookahed_s"),
    ("[detektion]\nlookahead_s = 3\n", {}, [], "detektion"),
    ("[detection]\nlookahead_s = -1\n", {}, [], "detection.lookahead_s"),
    ("[detection]\nlookahead_s = 'soon'\n", {}, [], "detection.lookahead_s"),
    ("[detection]\nconfirm_cycles = 2.5\n", {}, [], "detection.confirm_cycles"),
    ("[detection]\ncycle_s = true\n", {}, [], "detection.cycle_s"),
    ("[station]\nlat = 91\nlon = 0\n", {}, [], "station.lat_deg"),
    ("[station]\nlat = 45\n", {}, [], "station.lon_deg"),
    ("detection = 3\n", {}, [], "detection"),
    (None, {"GCS_DETECTION_CYCLE_S": "fast"}, [], "detection.cycle_s"),
    (None, {"GCS_NOPE_X": "1"}, [], "GCS_NOPE_X"),
    (None, {}, ["detection.horizontal_separation_m=0"], "detection.horizontal_separation_m"),
    (None, {}, ["detection.horizontal_separation_m"], "detection.horizontal_separation_m"),
    (None, {}, ["input.max_speed_mps=nan"], "input.max_speed_mps"),
    ("[fleet]\nsysids = [1, 0]\n", {}, [], "fleet.sysids[1]"),
    ("[fleet]\nsysids = [1, 1]\n", {}, [], "fleet.sysids"),
    ("[fleet]\nsysids = 3\n", {}, [], "fleet.sysids"),
    (None, {"GCS_FLEET_SYSIDS": "1,x"}, [], "fleet.sysids[1]"),
])
def test_bad_values_name_the_key(text: str | None, env: dict[str, str], flags: list[str], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(text, env, flags)
    assert key in str(info.value)


def test_lists_from_file_environment_and_flags() -> None:
    assert load_config("[fleet]\nsysids = [1, 2, 3]\n").fleet.sysids == (1, 2, 3)
    assert load_config(env={"GCS_FLEET_SYSIDS": "[4, 5]"}).fleet.sysids == (4, 5)
    assert load_config(overrides=["fleet.sysids=7"]).fleet.sysids == (7,)
    assert load_config(overrides=["fleet.sysids="]).fleet.sysids == ()


def test_not_toml_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config("[detection\nx=1", source="config file x.toml")


def test_describe_round_trips() -> None:
    cfg = load_config("[station]\nlat_deg = 1.5\nlon_deg = 2.5\n[detection]\nconfirm_cycles = 7\n"
                      "[fleet]\nsysids = [3, 4]\n")
    assert load_config(describe(cfg)) == cfg
    assert load_config(describe(Config())) == Config()


def test_resolver_must_keep_at_least_the_alert_zone_when_planning() -> None:
    text = "[detection]\nhorizontal_separation_m = 500\n[fleet]\nsysids = [1]\n"
    with pytest.raises(ConfigError, match=r"resolver\.separation_m"):
        load_config(text)
    assert load_config(text + "[resolver]\nseparation_m = 600\n").resolver.separation_m == 600.0
    assert load_config("[detection]\nhorizontal_separation_m = 500\n").fleet.sysids == ()  # not planning: fine


def test_resolver_keys_are_the_scenario_files_keys() -> None:
    cfg = load_config("[resolver]\nsteps = 12\nspeeds_mps = [4, 8]\n[resolution]\nalgorithm = \"basic\"\n")
    assert (cfg.resolver.steps, cfg.resolver.speeds_mps, cfg.resolution.algorithm) == (12, (4.0, 8.0), "basic")
    with pytest.raises(ConfigError, match=r"resolver\.ants"):
        load_config("[resolver]\nants = 0\n")


@pytest.mark.parametrize("sysid", [245, 255])
def test_fleet_refuses_a_ground_station_id(sysid: int) -> None:
    with pytest.raises(ConfigError, match=r"fleet\.sysids") as err:
        load_config(None, {}, [f"fleet.sysids=[1, {sysid}]"])
    assert str(sysid) in str(err.value)


def test_max_tracks_reaches_the_store() -> None:
    from gcs.counters import Counters
    from gcs.monitor import Monitor

    cfg = load_config(None, {}, ["input.max_tracks=7"])
    assert Monitor(cfg, Counters()).store._max_tracks == 7


@pytest.mark.parametrize("name", ["a/b", "x*", "", "two words", "a~b"])
def test_zenoh_station_must_be_one_key_chunk(name: str) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.station"):
        load_config(None, {}, [f"zenoh.station={name}"])
