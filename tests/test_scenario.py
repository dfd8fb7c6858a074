"""Scenario files: the packaged paper cell, loading by name and path, and bad values reported
with their keys."""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import invert, make_transform
from ftbridge.sim_devices.fields import ScenarioError
from ftbridge.sim_devices.scenario import (
    CommandedTrajectory,
    Creep,
    MountSpec,
    ScriptedTrajectory,
    WaveSegment,
    WaypointsSegment,
    load_scenario,
    packaged_scenarios,
    parse_scenario,
    scenario_from_dict,
)

pytestmark = pytest.mark.offline

Document = dict[str, Any]


def same(a: object, b: object) -> bool:
    """Equality of (nested) scenario dataclasses holding numpy arrays."""
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        return type(a) is type(b) and all(
            same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b))  # type: ignore[arg-type]
    return a == b


def paper_document() -> Document:
    text = (resources.files("ftbridge.sim_devices") / "scenarios" / "paper.toml").read_text()
    return tomllib.loads(text)


def test_paper_scenario_is_packaged_and_holds_the_papers_cell() -> None:
    assert "paper" in packaged_scenarios()
    scenario = load_scenario("paper")
    assert scenario.name == "paper"
    assert scenario.payload.weight_N == 176.032
    np.testing.assert_array_equal(scenario.payload.cog_m, [0.032, 0.013, 0.043])
    assert "IRB 6640" in scenario.robot.model
    assert "Omega160" in scenario.sensor.model
    assert "AT960" in scenario.tracker.model
    # the base is tilted against the tracker's vertical by a small angle
    z_base = scenario.robot.base_in_tracker[:3, 2]
    tilt_deg = np.degrees(np.arccos(z_base[2]))
    assert 0.05 < tilt_deg < 0.5
    trajectory = scenario.trajectory
    assert isinstance(trajectory, ScriptedTrajectory)
    assert trajectory.frame == "sensor_in_tracker"
    waypoints, _, wave = trajectory.segments
    assert isinstance(waypoints, WaypointsSegment)
    assert isinstance(wave, WaveSegment)
    # the identification starts at sensor Z down, then flips to Z up, then tilts
    z_axes = np.array([A[2, 2] for A in waypoints.poses])
    assert z_axes[0] == pytest.approx(-1.0)
    assert z_axes[1] == pytest.approx(1.0)
    assert len(waypoints.poses) >= 2 + 6
    assert np.all(np.abs(z_axes[2:]) < 0.95)
    # every effect is listed, and switched off
    assert scenario.effects.enabled() == ()


def test_loading_by_path_equals_loading_by_name(tmp_path: Path) -> None:
    text = (resources.files("ftbridge.sim_devices") / "scenarios" / "paper.toml").read_text()
    path = tmp_path / "my_cell.toml"
    path.write_text(text.replace('name = "paper"\n', ""))
    from_path = load_scenario(path)
    from_name = load_scenario("paper")
    assert from_path.name == "my_cell"  # the file's stem when the file names none
    assert same(dataclasses.replace(from_path, name="paper"), from_name)
    assert not same(from_path, from_name)


def test_unknown_packaged_name_lists_the_available_ones() -> None:
    with pytest.raises(ValueError, match=r"available: .*paper"):
        load_scenario("no_such_cell")


def test_invalid_toml_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="invalid TOML"):
        parse_scenario("[robot\nmodel = 1", source="broken.toml")


def test_mounts_derive_the_tmac_calibration_from_either_side() -> None:
    A_F_S = make_transform(np.eye(3), [0.0, 0.0, 0.05])
    A_F_T = make_transform(
        np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [0.1, 0.0, 0.02]
    )
    from_tmac = MountSpec(flange_to_sensor=A_F_S, flange_to_tmac=A_F_T)
    # A_T_S = A_F_T^-1 A_F_S
    np.testing.assert_allclose(from_tmac.A_T_S, invert(A_F_T) @ A_F_S, atol=1e-15)
    from_sensor = MountSpec(flange_to_sensor=A_F_S, tmac_to_sensor=from_tmac.A_T_S)
    np.testing.assert_allclose(from_sensor.A_F_T, A_F_T, atol=1e-15)


def test_a_commanded_trajectory_reads_from_toml() -> None:
    document = paper_document()
    document["trajectory"] = {
        "kind": "commanded",
        "frame": "flange_in_base",
        "start": {"xyz": [1.5, 0.0, 1.0], "quat_wxyz": [0.0, 1.0, 0.0, 0.0]},
        "max_speed_m_s": 0.25,
        "cycle_s": 0.004,
    }
    trajectory = scenario_from_dict(document).trajectory
    assert isinstance(trajectory, CommandedTrajectory)
    assert trajectory.max_speed_m_s == 0.25
    assert trajectory.max_accel_m_s2 == CommandedTrajectory.max_accel_m_s2  # the default
    np.testing.assert_allclose(trajectory.start[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)


def test_with_effect_switches_one_effect_on_and_sets_its_parameters() -> None:
    scenario = load_scenario("paper")
    changed = scenario.with_effect("creep", tau_s=3.0)
    assert changed.effects.enabled() == ("creep",)
    assert changed.effects.creep == Creep(enabled=True, tau_s=3.0, fraction=0.004)
    assert scenario.effects.enabled() == ()  # the original is untouched
    with pytest.raises(ValueError, match="unknown effect 'warp'"):
        scenario.with_effect("warp")
    with pytest.raises(ValueError, match="no parameter tau"):
        scenario.with_effect("creep", tau=3.0)
    with pytest.raises(ScenarioError, match=r"^effects\.creep\.tau_s: must be > 0"):
        scenario.with_effect("creep", tau_s=-1.0)


# --------------------------------------------------------------------------------------------
# Bad values: each is reported with its key
# --------------------------------------------------------------------------------------------


def _set(path: str, value: object) -> Callable[[Document], None]:
    """An edit that sets the value at a dotted path; ``[i]`` indexes lists."""

    def edit(document: Document) -> None:
        node: Any = document
        parts = path.replace("[", ".[").split(".")
        for part in parts[:-1]:
            node = node[int(part[1:-1])] if part.startswith("[") else node[part]
        last = parts[-1]
        if last.startswith("["):
            node[int(last[1:-1])] = value
        else:
            node[last] = value

    return edit


def _delete(path: str) -> Callable[[Document], None]:
    def edit(document: Document) -> None:
        node: Any = document
        parts = path.split(".")
        for part in parts[:-1]:
            node = node[part]
        del node[parts[-1]]

    return edit


BAD_VALUES = [
    (_set("sensor.noise", [0.3, 0.3]), "sensor.noise", "6 numbers"),
    (_set("sensor.noise", [0.3, 0.3, 0.3, -0.1, 0.03, 0.03]), "sensor.noise", ">= 0"),
    (_set("sensor.nosie", [0.3] * 6), "sensor.nosie", "unknown key"),
    (_set("sensor.counts_per_force", 0), "sensor.counts_per_force", "> 0"),
    (_set("sensor.ranges", [1.0, 1.0, 1.0, 1.0, 1.0, 0.0]), "sensor.ranges", "> 0"),
    (_set("sensor.temperature.tau_s", -5.0), "sensor.temperature.tau_s", "> 0"),
    (_set("payload.weight_N", -176.0), "payload.weight_N", "> 0"),
    (_set("payload.weight_N", "heavy"), "payload.weight_N", "expected a number"),
    (_set("payload.weight_N", True), "payload.weight_N", "expected a number"),
    (_set("payload.cog_m", [0.0, 0.0, float("nan")]), "payload.cog_m", "NaN"),
    (
        _set("payload.inertia_kgm2", [[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        "payload.inertia_kgm2",
        "symmetric",
    ),
    (_set("payload.inertia_kgm2", [0.3, -0.1, 0.2]), "payload.inertia_kgm2", ">= 0"),
    (_delete("payload.weight_N"), "payload.weight_N", "missing"),
    (_delete("payload"), "payload", "missing"),
    (
        _set("robot.base_in_tracker", {"xyz": [0, 0, 0], "quat_wxyz": [1.0, 0.1, 0.0, 0.0]}),
        "robot.base_in_tracker.quat_wxyz",
        "unit length",
    ),
    (
        _set("robot.base_in_tracker", {"xyz": [0, 0, 0], "rpy": [0, 0, 0]}),
        "robot.base_in_tracker",
        "expected { xyz, quat_wxyz }",
    ),
    (_set("robot.model_error_deg", float("nan")), "robot.model_error_deg", "finite"),
    (_set("robot.rate_hz", 0.0), "robot.rate_hz", "> 0"),
    (
        _set("mounts.flange_to_tmac", {"xyz": [0, 0, 0], "quat_wxyz": [1, 0, 0, 0]}),
        "mounts.tmac_to_sensor",
        "exactly one",
    ),
    (_set("tracker.beam_breaks", [[5.0, 4.0]]), "tracker.beam_breaks[0]", "start_s must be"),
    (
        _set("tracker.not_enough_leds", [[1.0, 3.0], [2.0, 4.0]]),
        "tracker.not_enough_leds[1]",
        "overlap",
    ),
    (_set("world.table_rate_hz", 0.0), "world.table_rate_hz", "must be in"),
    (_set("trajectory.kind", "dance"), "trajectory.kind", "'scripted', 'commanded'"),
    (_set("trajectory.frame", "tool"), "trajectory.frame", "flange_in_base"),
    (_set("trajectory.segments[1].move_s", 0.0), "trajectory.segments[1].move_s", "> 0"),
    (_set("trajectory.segments[1].type", "jump"), "trajectory.segments[1].type", "waypoints"),
    (
        _set("trajectory.segments[0].poses[3].euler_seq", "xyq"),
        "trajectory.segments[0].poses[3].euler_seq",
        "1 to 3 axes",
    ),
    (
        _set("trajectory.segments[0].poses[3].euler_deg", [1.0, 2.0]),
        "trajectory.segments[0].poses[3].euler_deg",
        "3 numbers",
    ),
    (_set("trajectory.segments[2].ramp_s", 40.0), "trajectory.segments[2].duration_s", "twice"),
    (
        _set("trajectory.segments[2].rotation_amplitude_deg", [0.0, -1.0, 0.0]),
        "trajectory.segments[2].rotation_amplitude_deg",
        ">= 0",
    ),
    (_set("trajectory.max_speed_m_s", 1.0), "trajectory.max_speed_m_s", "unknown key"),
    (_set("effects.creep.fraction", 2.0), "effects.creep.fraction", "must be in"),
    (_set("effects.creep.enabled", "yes"), "effects.creep.enabled", "true or false"),
    (_set("effects.warp", {"enabled": True}), "effects.warp", "unknown key"),
    (_set("effects.gravity_tilt.deg", [0.1, 45.0]), "effects.gravity_tilt.deg", "small"),
    (_set("effects.sensor_gain.matrix", [[1.0] * 6] * 5), "effects.sensor_gain.matrix", "6 x 6"),
    (_set("effects.contact.end_s", 100.0), "effects.contact.end_s", "must exceed start_s"),
    (_set("effects.dropouts.intervals", [[1.0]]), "effects.dropouts.intervals[0]", "2 numbers"),
    (_set("effects.time_offset.tracker_s", 5.0), "effects.time_offset.tracker_s", "must be in"),
    (_set("colour", "red"), "colour", "unknown key"),
]


@pytest.mark.parametrize(("edit", "key", "reason"), BAD_VALUES, ids=[b[1] for b in BAD_VALUES])
def test_a_bad_value_raises_value_error_naming_its_key(
    edit: Callable[[Document], None], key: str, reason: str
) -> None:
    document = copy.deepcopy(paper_document())
    scenario_from_dict(document)  # the unedited document is valid
    edit(document)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(document)
    assert isinstance(info.value, ValueError)
    assert info.value.key == key
    assert str(info.value).startswith(f"{key}: ")
    assert reason in info.value.reason


def test_a_commanded_cycle_must_be_a_whole_number_of_world_steps() -> None:
    document = paper_document()
    document["trajectory"] = {
        "kind": "commanded",
        "start": {"xyz": [1.5, 0.0, 1.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]},
        "cycle_s": 0.0045,
    }
    with pytest.raises(ScenarioError, match=r"^trajectory\.cycle_s: must be a whole number"):
        scenario_from_dict(document)


def test_scenario_dataclasses_built_in_code_are_checked_too() -> None:
    with pytest.raises(ScenarioError, match=r"^move_s: must be > 0"):
        WaypointsSegment(poses=(np.eye(4),), move_s=0.0)
    with pytest.raises(ScenarioError, match=r"^start: rotation block is not a proper rotation"):
        ScriptedTrajectory(start=np.diag([1.0, 1.0, -1.0, 1.0]))
    scenario = load_scenario("paper")
    with pytest.raises(ScenarioError, match=r"^trajectory: expected"):
        dataclasses.replace(scenario, trajectory="up and down")  # type: ignore[arg-type]
