from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.config import (
    LIMITS,
    NODE_NAME,
    PARAMETER_KEYS,
    POLICY_NAMES,
    AsyncIOParams,
    LoadingPolicyParams,
    OccupancyParams,
    RollingParams,
    SensorModelParams,
    dump_params,
    load_params,
    params_from_dict,
    params_to_dict,
)
from rolling_bonxai.errors import ConfigError
from tests.conftest import SHARED

SHIPPED_YAML = SHARED / "seed" / "rolling_bonxai_params.yaml"
ORIGINAL_README = SHARED / "seed" / "ORIGINAL_README.md"

# The original README's parameter tables, transcribed by hand.
README_DEFAULTS: dict[str, object] = {
    "frame_id": "map",
    "base_frame_id": "base_footprint",
    "topic_in": "/points",
    "occupancy.resolution": 0.05,
    "occupancy.occupancy_min_z": -100.0,
    "occupancy.occupancy_max_z": 100.0,
    "occupancy.occupancy_threshold": 0.5,
    "sensor_model.max_range": 30.0,
    "sensor_model.hit": 0.7,
    "sensor_model.miss": 0.4,
    "sensor_model.min": 0.12,
    "sensor_model.max": 0.97,
    "rolling.coordinate_system.chunk_size": 5.0,
    "rolling.transition_manager.hysteresis_ratio": 0.2,
    "rolling.loading_policy.name": "neighbourhood",
    "rolling.loading_policy.neighborhood.radius": 2,
    "rolling.loading_policy.planar.radius": 1,
    "rolling.loading_policy.planar.z_min": 0,
    "rolling.loading_policy.planar.z_max": 2,
    "rolling.loading_policy.planar.use_relative": False,
    "rolling.loading_policy.temporal.radius": 2,
    "rolling.loading_policy.temporal.age_weightage": 0.3,
    "rolling.loading_policy.temporal.max_age_s": 300,
    "rolling.storage.full_save_folder_path": "",
    "rolling.storage.url": "",
    "rolling.asyncio.enable_io": False,
    "rolling.asyncio.num_load_threads": 3,
    "rolling.asyncio.num_save_threads": 1,
    "rolling.asyncio.max_save_backlog_mib": 64,
    "rolling.asyncio.save_backlog_limit_mib": 256,
    "rolling.asyncio.idle_maintenance": True,
    "server.cleanup_interval_sec": 300.0,
    "stats.enable_stats": True,
    "stats.quick_stats": True,
    "stats.publish_occupied_voxels": True,
    "stats.publish_rate": 3.0,
}

# Written by hand from the original node's params file, comments and odd spacing included.
SHIPPED_YAML_TEXT = """\
rolling_bonxai_server_node:
  ros__parameters:
    frame_id: "map"
    base_frame_id: "zed_camera_link"
    topic_in: "/zed/zed_node/point_cloud/cloud_registered"

    occupancy:
      resolution: 0.05
      occupancy_min_z: -100.0
      occupancy_max_z: 100.0
      occupancy_threshold: 0.50
   \x20
    sensor_model:
      max_range: 10.0
      hit: 0.7
      miss: 0.4
      min: 0.12
      max: 0.97

    rolling:
      coordinate_system:
        chunk_size: 2.0 #double m
       \x20
      transition_manager:
        hysteresis_ratio: 0.2 #[0.01,1.0]

      loading_policy:
        name: "neighborhood" # "planar","temporal" ##String
        neighborhood:
          radius: 2 #int
        planar:
          radius: 1 #int
          z_min: 0 #int
          z_max: 2 #int
          use_relative: true #bool
        temporal:
          radius: 2 #int
          age_weightage: 0.3 #[0.01,1.0] double
          max_age_s: 300 #int in seconds

      storage:
        full_save_folder_path: "/home/tmp/bonxai_chunks"

      asyncio:
        enable_io: false
        num_load_threads: 3 #int
        num_save_threads: 1 #int

    server:
      cleanup_interval_sec: 120.0

    stats:
      enable_stats: true
      quick_stats: true
      publish_occupied_voxels: true
      publish_rate: 3.0 #Hz
"""

SHIPPED_VALUES: dict[str, object] = {
    **README_DEFAULTS,
    "base_frame_id": "zed_camera_link",
    "topic_in": "/zed/zed_node/point_cloud/cloud_registered",
    "sensor_model.max_range": 10.0,
    "rolling.coordinate_system.chunk_size": 2.0,
    "rolling.loading_policy.name": "neighborhood",
    "rolling.loading_policy.planar.use_relative": True,
    "rolling.storage.full_save_folder_path": "/home/tmp/bonxai_chunks",
    "server.cleanup_interval_sec": 120.0,
}


def _write(tmp_path: Path, text: str, name: str = "params.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _assert_same_types(flat: dict[str, object], expected: dict[str, object]) -> None:
    assert flat == expected
    for key, value in expected.items():
        assert type(flat[key]) is type(value), key


# --- defaults ---------------------------------------------------------------------------------


def test_defaults_equal_readme_table() -> None:
    params = RollingParams()
    assert tuple(README_DEFAULTS) == PARAMETER_KEYS
    _assert_same_types(params.flat_items(), README_DEFAULTS)
    assert params.voxels_per_chunk == 100
    assert params.rolling.loading_policy.canonical_name == "neighbourhood"


PORT_ONLY_KEYS = frozenset(
    {
        "rolling.storage.url",
        "rolling.asyncio.max_save_backlog_mib",
        "rolling.asyncio.save_backlog_limit_mib",
        "rolling.asyncio.idle_maintenance",
    }
)
"""Parameters this port added (the original's README does not list them)."""


def test_defaults_match_the_readme_file_when_present() -> None:
    if not ORIGINAL_README.is_file():
        pytest.skip(f"{ORIGINAL_README} is not present on this machine")
    row = re.compile(r"^(?P<name>[a-z_.]+) (?P<type>string|double|int|bool) (?P<default>\S+) ")
    found: dict[str, object] = {}
    for line in ORIGINAL_README.read_text(encoding="utf-8").splitlines():
        match = row.match(line)
        if match is None:
            continue
        name, kind, raw = match["name"], match["type"], match["default"]
        if name.split(".")[0] in {"neighborhood", "planar", "temporal"}:
            name = f"rolling.loading_policy.{name}"
        value: object
        if kind == "string":
            value = raw.strip('"')
        elif kind == "double":
            value = float(raw)
        elif kind == "int":
            value = int(raw)
        else:
            value = raw == "true"
        found[name] = value
    original = [k for k in PARAMETER_KEYS if k not in PORT_ONLY_KEYS]
    assert set(found) == set(original)
    flat = {k: v for k, v in RollingParams().flat_items().items() if k not in PORT_ONLY_KEYS}
    _assert_same_types(flat, {k: found[k] for k in original})


def test_sections_are_frozen_and_slotted() -> None:
    params = RollingParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.frame_id = "odom"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.occupancy.resolution = 0.1  # type: ignore[misc]
    assert not hasattr(params, "__dict__")
    assert not hasattr(params.rolling.asyncio, "__dict__")
    assert hash(params) == hash(RollingParams())


# --- the original's file ----------------------------------------------------------------------


def test_shipped_yaml_loads_as_is() -> None:
    if not SHIPPED_YAML.is_file():
        pytest.skip(f"{SHIPPED_YAML} (the original's params file) is not present here")
    params = load_params(SHIPPED_YAML)
    _assert_same_types(params.flat_items(), SHIPPED_VALUES)
    assert params.voxels_per_chunk == 40


def test_inline_copy_of_shipped_yaml_loads(tmp_path: Path) -> None:
    params = load_params(str(_write(tmp_path, SHIPPED_YAML_TEXT)))
    _assert_same_types(params.flat_items(), SHIPPED_VALUES)
    policy = params.rolling.loading_policy
    assert policy.canonical_name == "neighbourhood"
    assert policy.radius == 2
    if SHIPPED_YAML.is_file():
        assert load_params(SHIPPED_YAML) == params


# --- validation -------------------------------------------------------------------------------

BAD_VALUES: list[tuple[str, object, str]] = [
    ("occupancy.resolution", 0.0, "[0.0001, 10000]"),
    ("occupancy.resolution", -0.05, "[0.0001, 10000]"),
    ("occupancy.resolution", 1e-5, "[0.0001, 10000]"),
    ("occupancy.occupancy_min_z", -1e8, "[-1e+07, 1e+07]"),
    ("occupancy.resolution", math.inf, "finite"),
    ("occupancy.resolution", math.nan, "NaN"),
    ("occupancy.occupancy_threshold", 0.0, "(0, 1)"),
    ("occupancy.occupancy_threshold", 1.0, "(0, 1)"),
    ("occupancy.occupancy_threshold", 0.05, "between"),
    ("occupancy.occupancy_threshold", 0.99, "between"),
    ("occupancy.occupancy_min_z", 200.0, "occupancy.occupancy_max_z"),
    ("occupancy.occupancy_max_z", -200.0, "occupancy.occupancy_max_z"),
    ("sensor_model.max_range", 0.0, "(0, 10000]"),
    ("sensor_model.max_range", -1, "(0, 10000]"),
    ("sensor_model.max_range", 1e5, "(0, 10000]"),
    ("sensor_model.max_range", math.inf, "finite"),
    ("sensor_model.hit", 1.0, "(0, 1)"),
    ("sensor_model.hit", 1.5, "(0, 1)"),
    ("sensor_model.hit", 0.5, "(0.5, 1)"),
    ("sensor_model.hit", 0.3, "(0.5, 1)"),
    ("sensor_model.hit", 1.0 - 1e-10, "(0, 1)"),  # 1.0 in float32
    ("sensor_model.miss", 0.0, "(0, 1)"),
    ("sensor_model.miss", 0.5, "(0, 0.5)"),
    ("sensor_model.miss", 0.8, "(0, 0.5)"),
    ("sensor_model.miss", 1e-50, "(0, 1)"),  # 0.0 in float32
    ("sensor_model.min", 0.0, "(0, 1)"),
    ("sensor_model.min", 0.98, "sensor_model.max"),
    ("sensor_model.max", 1.0, "(0, 1)"),
    ("sensor_model.max", 0.1, "sensor_model.max"),
    ("rolling.coordinate_system.chunk_size", 0.0, "(0, 10000]"),
    ("rolling.coordinate_system.chunk_size", -2.0, "(0, 10000]"),
    ("rolling.coordinate_system.chunk_size", 9.3e18, "(0, 10000]"),
    ("rolling.coordinate_system.chunk_size", 100.0, "more than the 1290 allowed"),
    ("rolling.coordinate_system.chunk_size", math.inf, "finite"),
    ("rolling.coordinate_system.chunk_size", 2.01, "occupancy.resolution"),
    ("rolling.coordinate_system.chunk_size", 0.01, "0.05"),
    ("rolling.transition_manager.hysteresis_ratio", 0.0, "[0.01, 1.0]"),
    ("rolling.transition_manager.hysteresis_ratio", 0.005, "[0.01, 1.0]"),
    ("rolling.transition_manager.hysteresis_ratio", 1.5, "[0.01, 1.0]"),
    ("rolling.transition_manager.hysteresis_ratio", math.nan, "NaN"),
    ("rolling.loading_policy.name", "Neighbourhood", "'planar'"),
    ("rolling.loading_policy.name", "heading", "'neighbourhood', 'neighborhood', 'planar'"),
    ("rolling.loading_policy.name", "", "'temporal'"),
    ("rolling.loading_policy.neighborhood.radius", -1, "[0, 16]"),
    ("rolling.loading_policy.neighborhood.radius", 1000, "[0, 16]"),
    ("rolling.loading_policy.neighborhood.radius", 17, "exhaust memory"),
    ("rolling.loading_policy.planar.radius", -2, "[0, 16]"),
    ("rolling.loading_policy.planar.radius", 90, "[0, 16]"),
    ("rolling.loading_policy.planar.z_max", 40, "at most 32"),
    ("rolling.loading_policy.planar.z_min", -(10**7), "[-1000000, 1000000]"),
    ("rolling.loading_policy.planar.z_min", 3, "rolling.loading_policy.planar.z_max"),
    ("rolling.loading_policy.temporal.radius", -1, "[0, 16]"),
    ("rolling.loading_policy.temporal.radius", 10**30, "[0, 16]"),
    ("rolling.loading_policy.temporal.age_weightage", -0.1, "[0.0, 1.0]"),
    ("rolling.loading_policy.temporal.age_weightage", 1.01, "[0.0, 1.0]"),
    ("rolling.loading_policy.temporal.max_age_s", 0, "[1, 1000000000]"),
    ("rolling.loading_policy.temporal.max_age_s", -300, "[1, 1000000000]"),
    ("rolling.loading_policy.temporal.max_age_s", 10**10, "[1, 1000000000]"),
    ("rolling.asyncio.num_load_threads", 0, "[1, 64]"),
    ("rolling.asyncio.num_load_threads", 65, "[1, 64]"),
    ("rolling.asyncio.num_save_threads", 0, "[1, 64]"),
    ("rolling.asyncio.num_save_threads", 1000, "[1, 64]"),
    ("rolling.asyncio.max_save_backlog_mib", -1, "[0, 65536]"),
    ("rolling.asyncio.max_save_backlog_mib", 65_537, "[0, 65536]"),
    ("rolling.asyncio.save_backlog_limit_mib", -1, "[0, 65536]"),
    ("rolling.asyncio.save_backlog_limit_mib", 65_537, "[0, 65536]"),
    ("server.cleanup_interval_sec", 0.0, "> 0"),
    ("stats.publish_rate", 0.0, "> 0"),
    ("stats.publish_rate", -3.0, "> 0"),
    ("stats.publish_rate", math.inf, "finite"),
    ("frame_id", "", "non-empty"),
    ("topic_in", "  ", "non-empty"),
]


@pytest.mark.parametrize(("key", "value", "fragment"), BAD_VALUES)
def test_bad_value_names_key_value_and_range(key: str, value: object, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        RollingParams().with_overrides(**{key: value})
    message = str(info.value)
    assert key in message
    assert repr(float(value) if isinstance(value, int) else value) in message or (
        repr(value) in message
    )
    assert fragment in message


@pytest.mark.parametrize(("key", "value", "fragment"), BAD_VALUES)
def test_bad_value_in_a_file_names_file_and_key(
    tmp_path: Path, key: str, value: object, fragment: str
) -> None:
    # Write the bad value in dotted form next to the nested defaults (minus that key).
    nested = params_to_dict(RollingParams())
    *parents, leaf = key.split(".")
    node: Any = nested
    for part in parents:
        node = node[part]
    del node[leaf]
    body = {key: value, **nested}
    path = _write(tmp_path, yaml.safe_dump({NODE_NAME: {"ros__parameters": body}}))
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert str(path) in str(info.value)
    assert key in str(info.value)
    assert fragment in str(info.value)


def test_planar_relative_offsets_must_be_non_negative() -> None:
    relative = RollingParams().with_overrides(
        **{"rolling.loading_policy.planar.use_relative": True}
    )
    assert relative.rolling.loading_policy.planar.use_relative
    for name in ("z_min", "z_max"):
        key = f"rolling.loading_policy.planar.{name}"
        with pytest.raises(ConfigError, match=re.escape(key)) as info:
            relative.with_overrides(**{key: -1})
        assert "use_relative" in str(info.value)
    # Absolute ranges may be negative as long as z_min <= z_max.
    absolute = RollingParams().with_overrides(
        **{"rolling.loading_policy.planar.z_min": -3, "rolling.loading_policy.planar.z_max": -1}
    )
    assert absolute.rolling.loading_policy.planar.z_min == -3


def test_chunk_size_error_names_both_keys_and_nearest_sizes() -> None:
    with pytest.raises(ConfigError) as info:
        RollingParams().with_overrides(**{"rolling.coordinate_system.chunk_size": 2.02})
    message = str(info.value)
    assert "rolling.coordinate_system.chunk_size" in message
    assert "occupancy.resolution" in message
    assert "2 or 2.05" in message
    # Float noise in a whole number of voxels is fine.
    ok = RollingParams().with_overrides(
        **{"occupancy.resolution": 0.1, "rolling.coordinate_system.chunk_size": 0.3}
    )
    assert ok.voxels_per_chunk == 3


def test_enable_io_requires_a_folder() -> None:
    with pytest.raises(ConfigError) as info:
        RollingParams().with_overrides(**{"rolling.asyncio.enable_io": True})
    assert "set rolling.storage.full_save_folder_path" in str(info.value)
    ok = RollingParams().with_overrides(
        **{"rolling.asyncio.enable_io": True, "rolling.storage.full_save_folder_path": "/tmp/x"}
    )
    assert ok.rolling.asyncio.enable_io
    assert ok.rolling.storage.full_save_folder_path == "/tmp/x"


def test_direct_construction_validates_too() -> None:
    with pytest.raises(ConfigError, match=r"rolling\.asyncio\.num_load_threads = 0"):
        AsyncIOParams(num_load_threads=0)
    with pytest.raises(ConfigError, match=r"sensor_model\.hit"):
        SensorModelParams(hit=0.4)
    with pytest.raises(ConfigError, match=r"occupancy\.resolution: expected a float"):
        OccupancyParams(resolution="0.05")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^occupancy: expected a section"):
        RollingParams(occupancy={"resolution": 0.1})  # type: ignore[arg-type]


# --- types ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("occupancy.resolution", "0.05", "expected a float"),
        ("occupancy.resolution", True, "expected a float"),
        ("occupancy.resolution", None, "expected a float"),
        ("occupancy.resolution", [0.05], "expected a float"),
        ("rolling.asyncio.num_load_threads", 2.5, "expected an int"),
        ("rolling.asyncio.num_load_threads", "3", "expected an int"),
        ("rolling.asyncio.num_load_threads", False, "expected an int"),
        ("rolling.asyncio.max_save_backlog_mib", 0.5, "expected an int"),
        ("rolling.asyncio.max_save_backlog_mib", "64MB", "expected an int"),
        ("rolling.loading_policy.temporal.max_age_s", math.inf, "expected an int"),
        ("rolling.asyncio.enable_io", 0, "expected a bool"),
        ("rolling.asyncio.enable_io", "true", "expected a bool"),
        ("rolling.asyncio.idle_maintenance", 1, "expected a bool"),
        ("rolling.asyncio.idle_maintenance", "false", "expected a bool"),
        ("stats.enable_stats", 1, "expected a bool"),
        ("frame_id", 123, "expected a string"),
        ("rolling.storage.full_save_folder_path", None, "expected a string"),
        ("rolling.loading_policy.name", 1, "expected a string"),
    ],
)
def test_wrong_type_names_key_type_and_value(key: str, value: object, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        params_from_dict({key: value})
    message = str(info.value)
    assert message.startswith(f"{key}: {expected}")
    assert repr(value) in message


def test_int_for_float_and_integral_float_for_int_are_accepted(tmp_path: Path) -> None:
    text = f"""\
{NODE_NAME}:
  ros__parameters:
    sensor_model:
      max_range: 30
    rolling:
      loading_policy:
        temporal:
          max_age_s: 600.0
          radius: 3.0
    stats:
      publish_rate: 10
"""
    params = load_params(_write(tmp_path, text))
    assert params.sensor_model.max_range == 30.0
    assert type(params.sensor_model.max_range) is float
    assert params.stats.publish_rate == 10.0
    assert type(params.stats.publish_rate) is float
    assert params.rolling.loading_policy.temporal.max_age_s == 600
    assert type(params.rolling.loading_policy.temporal.max_age_s) is int
    assert type(params.rolling.loading_policy.temporal.radius) is int


def test_infinite_height_filter_is_allowed() -> None:
    params = params_from_dict({"occupancy": {"occupancy_min_z": -math.inf}})
    assert params.occupancy.occupancy_min_z == -math.inf
    assert load_params_text_round_trip(params) == params


def load_params_text_round_trip(params: RollingParams) -> RollingParams:
    data = yaml.safe_load(dump_params(params))
    return params_from_dict(data[NODE_NAME]["ros__parameters"])


# --- keys -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tree", "key", "suggestion"),
    [
        ({"occupancy": {"resolutoin": 0.1}}, "occupancy.resolutoin", "occupancy.resolution"),
        (
            {"rolling.asyncio.num_load_thread": 2},
            "rolling.asyncio.num_load_thread",
            "rolling.asyncio.num_load_threads",
        ),
        (
            {"rolling": {"loading_policy": {"neighbourhood": {"radius": 1}}}},
            "rolling.loading_policy.neighbourhood",
            "rolling.loading_policy.neighborhood",
        ),
        ({"sensor_model": {"hit_prob": 0.7}}, "sensor_model.hit_prob", "sensor_model.hit"),
        ({"stat": {"publish_rate": 1.0}}, "stat", "stats"),
    ],
)
def test_unknown_key_names_it_and_suggests(
    tree: dict[str, object], key: str, suggestion: str
) -> None:
    with pytest.raises(ConfigError) as info:
        params_from_dict(tree)
    message = str(info.value)
    assert f"unknown parameter {key!r}" in message
    assert f"did you mean {suggestion!r}" in message


def test_unknown_key_without_a_close_match() -> None:
    with pytest.raises(ConfigError, match=r"unknown parameter 'zzzzzz'$"):
        params_from_dict({"zzzzzz": 1})


def test_with_overrides_rejects_unknown_key() -> None:
    with pytest.raises(ConfigError, match=re.escape("did you mean 'stats.publish_rate'")):
        RollingParams().with_overrides(**{"stats.publish_rat": 1.0})


def test_section_and_parameter_shapes() -> None:
    with pytest.raises(ConfigError, match="stats is a section"):
        params_from_dict({"stats": 3})
    with pytest.raises(
        ConfigError, match=re.escape("occupancy.resolution is a parameter, not a section")
    ):
        params_from_dict({"occupancy": {"resolution": {"value": 0.1}}})
    # An empty section (written "stats:" in YAML) takes the defaults.
    assert params_from_dict({"stats": None, "rolling": {}}) == RollingParams()
    with pytest.raises(ConfigError, match="ros__parameters: expected a mapping"):
        params_from_dict([1, 2])  # type: ignore[arg-type]


def test_dotted_nested_and_mixed_forms_agree() -> None:
    dotted = params_from_dict(
        {
            "occupancy.resolution": 0.1,
            "rolling.coordinate_system.chunk_size": 2.0,
            "rolling.loading_policy.name": "planar",
            "rolling.loading_policy.planar.radius": 3,
        }
    )
    nested = params_from_dict(
        {
            "occupancy": {"resolution": 0.1},
            "rolling": {
                "coordinate_system": {"chunk_size": 2.0},
                "loading_policy": {"name": "planar", "planar": {"radius": 3}},
            },
        }
    )
    mixed = params_from_dict(
        {
            "occupancy": {"resolution": 0.1},
            "rolling": {"coordinate_system.chunk_size": 2.0},
            "rolling.loading_policy": {"name": "planar", "planar.radius": 3},
        }
    )
    assert dotted == nested == mixed
    assert dotted.rolling.loading_policy.radius == 3
    assert dotted.rolling.loading_policy.canonical_name == "planar"
    assert dotted.voxels_per_chunk == 20


def test_key_given_twice_is_an_error() -> None:
    with pytest.raises(ConfigError, match=re.escape("occupancy.resolution is given twice")):
        params_from_dict({"occupancy": {"resolution": 0.1}, "occupancy.resolution": 0.1})


def test_flat_items_and_with_overrides() -> None:
    params = RollingParams()
    flat = params.flat_items()
    assert list(flat) == list(PARAMETER_KEYS)
    changed = params.with_overrides(**{"rolling.storage.full_save_folder_path": "/tmp/x"})
    assert changed.rolling.storage.full_save_folder_path == "/tmp/x"
    assert params.rolling.storage.full_save_folder_path == ""
    assert params_from_dict(flat) == params
    assert changed.with_overrides() == changed


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_policy_names_and_radius(name: str) -> None:
    policy = LoadingPolicyParams(name=name)
    assert policy.canonical_name in {"neighbourhood", "planar", "temporal"}
    expected = {"planar": 1, "temporal": 2}.get(policy.canonical_name, 2)
    assert policy.radius == expected


# --- files ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "node_key",
    ["/**", "rolling_bonxai_server_node", "rolling_bonxai_server", "/rolling_bonxai_server"],
)
def test_accepted_node_keys(tmp_path: Path, node_key: str) -> None:
    text = f'"{node_key}":\n  ros__parameters:\n    occupancy.resolution: 0.1\n'
    assert load_params(_write(tmp_path, text)).occupancy.resolution == 0.1


def test_wildcard_and_node_sections_merge_node_wins(tmp_path: Path) -> None:
    text = f"""\
/**:
  ros__parameters:
    frame_id: odom
    occupancy:
      resolution: 0.1
{NODE_NAME}:
  ros__parameters:
    occupancy.resolution: 0.2
"""
    params = load_params(_write(tmp_path, text))
    assert params.frame_id == "odom"
    assert params.occupancy.resolution == 0.2


def test_unknown_node_key_lists_accepted_names(tmp_path: Path) -> None:
    text = "rolling_bonxai_server_nod:\n  ros__parameters:\n    frame_id: map\n"
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    message = str(info.value)
    assert "'rolling_bonxai_server_nod'" in message
    for key in ("'/**'", "'rolling_bonxai_server'", "'rolling_bonxai_server_node'"):
        assert key in message
    assert "did you mean 'rolling_bonxai_server_node'" in message


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "expected a ROS 2 parameters file"),
        ("- 1\n- 2\n", "expected a ROS 2 parameters file"),
        (f"{NODE_NAME}:\n  frame_id: map\n", "exactly one key 'ros__parameters'"),
        (f"{NODE_NAME}:\n  ros__parameters: 3\n", "ros__parameters must be a mapping"),
        (
            f"{NODE_NAME}:\n  ros__parameters:\n    frame_id: map\n"
            f"/{NODE_NAME}:\n  ros__parameters:\n    frame_id: map\n",
            "given twice",
        ),
    ],
)
def test_bad_file_layout(tmp_path: Path, text: str, fragment: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=re.escape(fragment)) as info:
        load_params(path)
    assert str(path) in str(info.value)


def test_empty_ros_parameters_gives_defaults(tmp_path: Path) -> None:
    path = _write(tmp_path, f"{NODE_NAME}:\n  ros__parameters:\n")
    assert load_params(path) == RollingParams()


def test_yaml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    text = f"{NODE_NAME}:\n  ros__parameters:\n    frame_id: map\n    occupancy: [1, 2\n"
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    message = str(info.value)
    assert str(path) in message
    assert "YAML syntax error" in message
    assert re.search(r"line [45], column \d+", message)

    text = f"{NODE_NAME}:\n  ros__parameters:\n    frame_id: map\n   bad: indent: here\n"
    with pytest.raises(ConfigError, match=r"line 4, column \d+: YAML syntax error"):
        load_params(_write(tmp_path, text, "indent.yaml"))


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read parameters file"):
        load_params(tmp_path / "nope.yaml")


def test_dump_defaults_and_round_trip(tmp_path: Path) -> None:
    text = dump_params()
    data = yaml.safe_load(text)
    assert list(data) == [NODE_NAME]
    assert data[NODE_NAME]["ros__parameters"] == params_to_dict(RollingParams())
    assert load_params(_write(tmp_path, text)) == RollingParams()
    shipped = load_params(_write(tmp_path, SHIPPED_YAML_TEXT, "shipped.yaml"))
    assert load_params(_write(tmp_path, dump_params(shipped), "again.yaml")) == shipped


def test_params_to_dict_is_nested() -> None:
    tree = params_to_dict(RollingParams())
    assert tree["rolling"]["asyncio"]["num_load_threads"] == 3
    assert tree["rolling"]["loading_policy"]["planar"]["z_max"] == 2
    assert params_from_dict(tree) == RollingParams()


_TEXT = st.text(
    alphabet=st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")),
    min_size=1,
    max_size=12,
).filter(lambda s: s.strip() != "")
_FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@st.composite
def _valid_params(draw: st.DrawFn) -> RollingParams:
    resolution = draw(st.sampled_from([0.01, 0.02, 0.05, 0.1, 0.25, 0.5]))
    n = draw(st.integers(min_value=1, max_value=400))
    z = sorted([draw(_FINITE | st.just(math.inf)), draw(_FINITE | st.just(-math.inf))])
    use_relative = draw(st.booleans())
    if use_relative:
        z_chunks = [draw(st.integers(0, 16)), draw(st.integers(0, 16))]
    else:
        z_low = draw(st.integers(-50, 50))
        z_chunks = [z_low, z_low + draw(st.integers(0, 32))]
    enable_io = draw(st.booleans())
    folder = draw(_TEXT) if enable_io else draw(st.just("") | _TEXT)
    flat: dict[str, object] = {
        "frame_id": draw(_TEXT),
        "base_frame_id": draw(st.just("") | _TEXT),
        "topic_in": draw(_TEXT),
        "occupancy.resolution": resolution,
        "occupancy.occupancy_min_z": z[0],
        "occupancy.occupancy_max_z": z[1],
        "occupancy.occupancy_threshold": draw(st.floats(0.31, 0.69)),
        "sensor_model.max_range": draw(st.floats(1e-3, 1e4)),
        "sensor_model.hit": draw(st.floats(0.5001, 0.9999)),
        "sensor_model.miss": draw(st.floats(1e-4, 0.4999)),
        "sensor_model.min": draw(st.floats(1e-4, 0.3)),
        "sensor_model.max": draw(st.floats(0.7, 0.9999)),
        "rolling.coordinate_system.chunk_size": n * resolution,
        "rolling.transition_manager.hysteresis_ratio": draw(st.floats(0.01, 1.0)),
        "rolling.loading_policy.name": draw(st.sampled_from(POLICY_NAMES)),
        "rolling.loading_policy.neighborhood.radius": draw(st.integers(0, 10)),
        "rolling.loading_policy.planar.radius": draw(st.integers(0, 10)),
        "rolling.loading_policy.planar.z_min": z_chunks[0],
        "rolling.loading_policy.planar.z_max": z_chunks[1],
        "rolling.loading_policy.planar.use_relative": use_relative,
        "rolling.loading_policy.temporal.radius": draw(st.integers(0, 10)),
        "rolling.loading_policy.temporal.age_weightage": draw(st.floats(0.0, 1.0)),
        "rolling.loading_policy.temporal.max_age_s": draw(st.integers(1, 10**9)),
        "rolling.storage.full_save_folder_path": folder,
        "rolling.asyncio.enable_io": enable_io,
        "rolling.asyncio.num_load_threads": draw(st.integers(1, 64)),
        "rolling.asyncio.num_save_threads": draw(st.integers(1, 64)),
        "rolling.asyncio.max_save_backlog_mib": draw(st.integers(0, 65_536)),
        "rolling.asyncio.idle_maintenance": draw(st.booleans()),
        "server.cleanup_interval_sec": draw(st.floats(1e-3, 1e6)),
        "stats.enable_stats": draw(st.booleans()),
        "stats.quick_stats": draw(st.booleans()),
        "stats.publish_occupied_voxels": draw(st.booleans()),
        "stats.publish_rate": draw(st.floats(1e-3, 1e3)),
    }
    return params_from_dict(flat)


@settings(max_examples=60, deadline=None)
@given(params=_valid_params())
def test_dump_load_round_trip_property(
    tmp_path_factory: pytest.TempPathFactory, params: Any
) -> None:
    path = tmp_path_factory.mktemp("rt") / "params.yaml"
    path.write_text(dump_params(params), encoding="utf-8")
    loaded = load_params(path)
    assert loaded == params
    _assert_same_types(loaded.flat_items(), params.flat_items())
    assert params.with_overrides(**params.flat_items()) == params


# --- hostile and surprising files (issue 7 item 5) ---------------------------------------------


def _node(body: str) -> str:
    indented = "\n".join(f"    {line}" for line in body.splitlines())
    return f"{NODE_NAME}:\n  ros__parameters:\n{indented}\n"


@pytest.mark.parametrize(
    ("body", "key", "shown"),
    [
        ("rolling:\n  loading_policy:\n    neighborhood:\n      radius: 1:30", "radius", "'1:30'"),
        ("rolling:\n  asyncio:\n    num_load_threads: 0o3", "num_load_threads", "'0o3'"),
        ("rolling:\n  asyncio:\n    num_load_threads: 0x3", "num_load_threads", "'0x3'"),
        ("rolling:\n  asyncio:\n    num_load_threads: 1_0", "num_load_threads", "'1_0'"),
        ("rolling:\n  asyncio:\n    num_load_threads: 010", "num_load_threads", "'010'"),
        ("occupancy:\n  resolution: 1:30.5", "occupancy.resolution", "'1:30.5'"),
        ("occupancy:\n  resolution: 0_0.05", "occupancy.resolution", "'0_0.05'"),
        ("occupancy:\n  resolution: 2001-12-14", "occupancy.resolution", "'2001-12-14'"),
    ],
)
def test_yaml_1_1_number_forms_are_refused_for_numeric_keys(
    tmp_path: Path, body: str, key: str, shown: str
) -> None:
    with pytest.raises(ConfigError) as info:
        load_params(_write(tmp_path, _node(body)))
    message = str(info.value)
    assert key in message and shown in message
    assert "plain decimal number" in message


def test_sexagesimal_radius_is_not_read_as_90(tmp_path: Path) -> None:
    """Today's main reads ``radius: 1:30`` as 90 and then exhausts memory."""
    body = "rolling:\n  loading_policy:\n    neighborhood:\n      radius: 1:30"
    with pytest.raises(ConfigError, match=r"rolling\.loading_policy\.neighborhood\.radius"):
        load_params(_write(tmp_path, _node(body)))


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (_node("frame_id: &a map\ntopic_in: *a"), "anchors"),
        (_node("occupancy: !!map {resolution: 0.1}"), "explicit tags"),
        (_node("sensor_model:\n  max_range: !!float 10"), "explicit tags"),
        (_node("stats:\n  publish_rate: 3.0\n  publish_rate: 4.0"), "given twice"),
        (_node("frame_id: " + "[" * 200 + "]" * 200), "nested deeper than 12"),
        (_node("frame_id: [" + ", ".join(["1"] * 5000) + "]"), "more than 4000 values"),
        ("# " + "x" * (70 * 1024), "more than the 65536 allowed"),
        (b"\xff\xfe".decode("latin-1"), "rolling_bonxai_server_node"),
    ],
)
def test_hostile_files_get_a_config_error(tmp_path: Path, text: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_params(_write(tmp_path, text))
    assert fragment in str(info.value)
    assert str(tmp_path) in str(info.value)


def test_alias_bomb_is_refused_at_the_first_alias(tmp_path: Path) -> None:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 10)]
    with pytest.raises(ConfigError, match="anchors"):
        load_params(_write(tmp_path, "\n".join(lines)))


def test_merge_keys_are_plain_keys(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown parameter '<<'"):
        load_params(_write(tmp_path, _node("<<: {frame_id: odom}")))


def test_huge_values_are_not_echoed(tmp_path: Path) -> None:
    huge = "x" * 30_000
    with pytest.raises(ConfigError) as info:
        load_params(_write(tmp_path, _node(f"occupancy:\n  resolution: {huge}")))
    assert len(str(info.value)) < 600
    assert "xxx..." in str(info.value)
    with pytest.raises(ConfigError) as info:
        params_from_dict({"occupancy.resolution": list(range(10_000))})
    assert len(str(info.value)) < 300


def test_numbers_beyond_the_ranges_are_refused_not_overflowed() -> None:
    with pytest.raises(ConfigError, match=r"chunk_size = 9\.3e\+18 is invalid"):
        params_from_dict({"rolling.coordinate_system.chunk_size": 9.3e18})
    with pytest.raises(ConfigError, match=r"<int of \d+ bits>"):
        params_from_dict({"rolling.loading_policy.neighborhood.radius": 10**400})


def test_limits_table_matches_the_checks() -> None:
    companions: dict[str, dict[str, object]] = {
        "occupancy.resolution": {"rolling.coordinate_system.chunk_size": 1e4},
        "rolling.coordinate_system.chunk_size": {"occupancy.resolution": 10.0},
    }
    for key, (_, high) in LIMITS.items():
        extra = companions.get(key, {})
        inside = RollingParams().with_overrides(**{key: high, **extra})
        assert inside.flat_items()[key] == high
        too_big = high * 2 if isinstance(high, int) else high * 1.5
        with pytest.raises(ConfigError, match=re.escape(f"{key} = ")):
            RollingParams().with_overrides(**{key: too_big, **extra})


def test_dump_quotes_strings_that_look_like_numbers(tmp_path: Path) -> None:
    params = RollingParams().with_overrides(frame_id="1e3", topic_in="012")
    path = tmp_path / "p.yaml"
    path.write_text(dump_params(params), encoding="utf-8")
    assert load_params(path) == params
