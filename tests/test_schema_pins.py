"""What the configuration and scenario readers produce, pinned: the shipped files load to
the objects of the golden files, and each bad file gives exactly the error lines below."""

from __future__ import annotations

import copy
import tomllib
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from schema_plain import golden, plain

from ftbridge.daemon.config import load_config, parse_config
from ftbridge.errors import ConfigError, DatasetError
from ftbridge.estimator.dataset import read_dataset
from ftbridge.sim_devices.fields import ScenarioError
from ftbridge.sim_devices.scenario import load_scenario, scenario_from_dict

pytestmark = pytest.mark.offline

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD_CONFIG = ROOT / "systemd" / "ftbridge.toml"


def example_block(name: str) -> str:
    """The commented-out example ``name`` of systemd/ftbridge.toml, uncommented."""
    lines = SYSTEMD_CONFIG.read_text(encoding="utf-8").splitlines()
    start = lines.index(f"# >>> example: {name}")
    end = lines.index(f"# <<< example: {name}", start)
    return "\n".join(line[1:] for line in lines[start + 1 : end]) + "\n"


def dataset_folder(folder: Path, meta: str) -> Path:
    """A valid two-row session in ``folder`` with ``meta`` as its meta.toml."""
    (folder / "ft.csv").write_text("t,fx,fy,fz,tx,ty,tz\n0,1,2,3,4,5,6\n1,1,2,3,4,5,6\n")
    pose = "t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n1,0,0,0,1,0,0,0\n"
    (folder / "tracker.csv").write_text(pose)
    (folder / "meta.toml").write_text(meta)
    return folder


def paper_document() -> dict[str, Any]:
    text = (resources.files("ftbridge.sim_devices") / "scenarios" / "paper.toml").read_text()
    return tomllib.loads(text)


def test_the_shipped_configuration_loads_to_its_golden_objects() -> None:
    assert plain(load_config(SYSTEMD_CONFIG)) == golden("config_systemd")


def test_the_device_example_loads_to_its_golden_objects() -> None:
    text = SYSTEMD_CONFIG.read_text(encoding="utf-8") + "\n" + example_block("devices")
    table = tomllib.loads(example_block("devices"))
    # the example's sections replace the file's own ones (none of them is set there)
    assert not set(table) & set(tomllib.loads(SYSTEMD_CONFIG.read_text(encoding="utf-8")))
    assert plain(parse_config(text)) == golden("config_devices")


def test_the_paper_scenario_loads_to_its_golden_objects() -> None:
    assert plain(load_scenario("paper")) == golden("scenario_paper")


def busy_document() -> dict[str, Any]:
    """The paper cell, commanded, with every effect on and every kind of value set."""
    document = paper_document()
    document["trajectory"] = {
        "kind": "commanded",
        "frame": "flange_in_base",
        "start": {"xyz": [1.5, 0.0, 1.0], "euler_seq": "ZYX", "euler_deg": [10.0, 170.0, 5.0]},
        "max_speed_m_s": 0.25,
        "cycle_s": 0.004,
    }
    for effect in document["effects"].values():
        effect["enabled"] = True
    document["effects"]["dropouts"]["intervals"] = [[1, 2.5], [3.0, 4]]
    document["tracker"]["beam_breaks"] = [[0.5, 0.75]]
    document["sensor"]["counts_per_force"] = 1000000
    document["payload"]["inertia_kgm2"] = [0.1, 0.2, 0.3]
    return document


def test_a_commanded_scenario_with_every_effect_loads_to_its_golden_objects() -> None:
    document = busy_document()
    assert plain(scenario_from_dict(document, name="busy")) == golden("scenario_commanded")


BAD_CONFIGS = [
    (
        '[filter]\nrate_hz = "fast"\nprocss_variance = [1, 2]\n[output]\nencoding = "xml"\n'
        '[cell]\nname = "a/b"\n',
        [
            "filter.rate_hz: expected a number, got 'fast'",
            "filter.procss_variance: unknown key (did you mean 'process_variance'?); known keys: "
            "measurement_density, measurement_variance, model, process_density, "
            "process_variance, rate_hz, steady_state, torque_process_density, "
            "torque_process_variance",
            "output.encoding: expected one of 'protobuf', 'json', got 'xml'",
            "cell: name must be a non-empty zenoh key chunk without '/', '*', '$', '?', '#' "
            "or spaces",
        ],
    ),
    (
        "[filter]\nprocess_variance = [1e-4]",
        ["filter.process_variance: expected a list of 2 numbers, got [0.0001]"],
    ),
    (
        "[filter]\nprocess_variance = [1e-4, 2e-4, 3e-4]",
        ["filter.process_variance: expected a list of 2 numbers, got [0.0001, 0.0002, 0.0003]"],
    ),
    (
        "[filter]\nprocess_variance = 0.1",
        ["filter.process_variance: expected a list of 2 numbers, got 0.1"],
    ),
    (
        "[filter]\nprocess_variance = [1e-4, true]",
        ["filter.process_variance[1]: expected a number, got True"],
    ),
    (
        "[filter]\nmeasurement_variance = -0.1",
        ["filter: measurement_variance must be positive, got -0.1"],
    ),
    (
        "[filter]\nmeasurement_variance = nan",
        ["filter.measurement_variance: expected a finite number, got nan"],
    ),
    ("[filter]\nrate_hz = 0", ["filter: rate_hz must be positive, got 0.0"]),
    # every numeric section refuses NaN and infinity by its key, before its own checks
    ("[filter]\nrate_hz = inf", ["filter.rate_hz: expected a finite number, got inf"]),
    (
        "[sync]\nmax_extrapolation_ms = inf",
        ["sync.max_extrapolation_ms: expected a finite number, got inf"],
    ),
    ("[can]\npoll_rate_hz = nan", ["can.poll_rate_hz: expected a finite number, got nan"]),
    ("[record]\nrotate_mb = inf", ["record.rotate_mb: expected a finite number, got inf"]),
    (
        "[inertial]\nrotation_span_ms = nan",
        ["inertial.rotation_span_ms: expected a finite number, got nan"],
    ),
    (
        "[control]\ntcp_position_m = [0, nan, 0]",
        ["control.tcp_position_m[1]: expected a finite number, got nan"],
    ),
    (
        "[services]\nidentify_history_s = -inf",
        ["services.identify_history_s: expected a finite number, got -inf"],
    ),
    (
        "[calibrate]\nworkspace_min_m = [0, 0, -inf]",
        ["calibrate.workspace_min_m[2]: expected a finite number, got -inf"],
    ),
    (
        "[filter]\nmodel = 'discrete'",
        ["filter.model: expected one of 'per_sample', 'continuous', got 'discrete'"],
    ),
    (
        "[filter]\nprocess_density = [0.1, 0.5]",
        ["filter: process_density: not read with model = 'per_sample'"],
    ),
    (
        "[filter]\nprocess_noise = [1e-2, 2e-2]\nprocess_variance = [1e-4, 5e-4]",
        ["filter.process_noise: replaced by filter.process_variance; remove process_noise"],
    ),
    ("[filter]\nmeasurement_noise = 'x'", ["filter.measurement_noise: expected a number, got 'x'"]),
    ("[filter]\nsteady_state = 1", ["filter.steady_state: expected true or false, got 1"]),
    ("filter = 3", ["filter: expected a table, got 3"]),
    ("[state]\ndir = 5", ["state.dir: expected a path string, got 5"]),
    ("[state]\ndir = ''", ["state.dir: expected a path string, got ''"]),
    ("[cell]\nname = 7", ["cell.name: expected a string, got 7"]),
    ("[realtime]\npriority = 100", ["realtime: priority must be 0 (off) to 99, got 100"]),
    ("[realtime]\npriority = 2.5", ["realtime.priority: expected an integer, got 2.5"]),
    ("[realtime]\npriority = '2'", ["realtime.priority: expected an integer, got '2'"]),
    (
        "[netft]\ncalibration_source = 'tcp'",
        [
            "netft: calibration_source = 'tcp' needs ft_sequence_stride (internal rate / RDT "
            "rate, e.g. 7 for 1000 Hz on a 7000 Hz box): READCALINFO carries no rates"
        ],
    ),
    ("[netft]\nft_sequence_stride = 0", ["netft: ft_sequence_stride must be >= 1, got 0"]),
    (
        "[control]\ntcp_quat_wxyz = [1.0, 0.0, 0.0]",
        ["control.tcp_quat_wxyz: expected a list of 4 numbers, got [1.0, 0.0, 0.0]"],
    ),
    (
        "[control]\ntcp_quat_wxyz = [1.0, 1.0, 0.0, 0.0]",
        ["control: tcp_quat_wxyz must be a unit quaternion, got (1.0, 1.0, 0.0, 0.0)"],
    ),
    ("[control]\nrest_force_N = 0", ["control: rest_force_N must be a positive number, got 0.0"]),
    (
        "[control]\nrest_rotation_deg = -0.1",
        ["control: rest_rotation_deg must be a positive number, got -0.1"],
    ),
    ("[control]\nrest_span_s = nan", ["control.rest_span_s: expected a finite number, got nan"]),
    (
        "[control]\nrest_torque_Nm = inf",
        ["control.rest_torque_Nm: expected a finite number, got inf"],
    ),
    (
        "[calibrate]\nworkspace_min_m = [0, 0, 'x']\nspeed_m_s = -1",
        ["calibrate.workspace_min_m[2]: expected a number, got 'x'"],
    ),
    ("[calibrate]\nspeed_m_s = -1", ["calibrate: speed_m_s must be a positive number, got -1.0"]),
    ("[foxglove]\nport = 70000", ["foxglove: port must be 0..65535, got 70000"]),
    ("[zenoh]\nmode = 'peer'\n[zenoh.listen]\nendpoints = 3", None),
    ("zenoh = 'peer'", ["zenoh: expected a table, got 'peer'"]),
    (
        "[nonsense]\n",
        [
            "nonsense: unknown key; known keys: calibrate, can, cell, control, filter, foxglove, "
            "inertial, netft, output, realtime, record, robot, ros2, sensor, services, state, "
            "sync, tool, tracker, zenoh"
        ],
    ),
    (
        "[robot]\nenabeld = true\nport = 'x'\n[tracker]\nport = 1.5\n",
        [
            "robot.enabeld: unknown key (did you mean 'enabled'?); known keys: controller_host, "
            "enabled, host, measured_force_layout, port, receive_buffer_bytes",
            "robot.port: expected an integer, got 'x'",
            "tracker.port: expected an integer, got 1.5",
        ],
    ),
]


@pytest.mark.parametrize(("text", "lines"), BAD_CONFIGS)
def test_a_bad_configuration_gives_exactly_these_lines(text: str, lines: list[str] | None) -> None:
    if lines is None:  # [zenoh] is zenoh's to check: passed through
        parse_config(text, "f.toml")
        return
    with pytest.raises(ConfigError) as info:
        parse_config(text, "f.toml")
    head, *found = str(info.value).split("\n  ")
    assert head == "f.toml: invalid configuration:"
    assert sorted(found) == sorted(lines)


def test_a_deprecated_key_warns_with_the_value_it_is_read_as() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parse_config("[filter]\nprocess_noise = [1e-2, 2e-2]", "old.toml")
    assert [str(w.message) for w in caught] == [
        "old.toml: filter.process_noise is deprecated: it held standard deviations and is read "
        "as filter.process_variance = [0.0001, 0.0004], the same filter; write that instead, or "
        "remove the key for the paper's value (README, Configuration)"
    ]


def _edited(path: str, value: object) -> dict[str, Any]:
    document = copy.deepcopy(paper_document())
    node: Any = document
    parts = path.replace("[", ".[").split(".")
    for part in parts[:-1]:
        node = node[int(part[1:-1])] if part.startswith("[") else node[part]
    last = parts[-1]
    if value is DELETE:
        del node[last]
    elif last.startswith("["):
        node[int(last[1:-1])] = value
    else:
        node[last] = value
    return document


DELETE = object()

BAD_SCENARIOS = [
    ("sensor.noise", [0.3, 0.3], "sensor.noise: expected a list of 6 numbers, got [0.3, 0.3]"),
    (
        "sensor.nosie",
        [0.3] * 6,
        "sensor.nosie: unknown key (did you mean 'noise'?); known keys: counts_per_force, "
        "counts_per_torque, model, noise, offsets, ranges, rate_hz, temperature",
    ),
    ("payload.weight_N", "heavy", "payload.weight_N: expected a number, got 'heavy'"),
    ("payload.weight_N", True, "payload.weight_N: expected a number, got True"),
    ("payload.weight_N", -1.0, "payload.weight_N: must be > 0, got -1.0"),
    ("payload.weight_N", DELETE, "payload.weight_N: missing; it is required"),
    ("payload", DELETE, "payload: missing; it is required"),
    ("payload", 3, "payload: expected a table { weight_N, cog_m }, got 3"),
    ("robot.model", 3, "robot.model: expected a string, got 3"),
    (
        "robot.base_in_tracker",
        {"xyz": [0, 0, 0], "rpy": [0, 0, 0]},
        "robot.base_in_tracker: expected { xyz, quat_wxyz } or { xyz, euler_seq, euler_deg }, "
        "got the keys ['rpy', 'xyz']",
    ),
    (
        "trajectory.kind",
        "dance",
        "trajectory.kind: expected one of 'scripted', 'commanded', got 'dance'",
    ),
    (
        "trajectory.segments[1].type",
        "jump",
        "trajectory.segments[1].type: expected one of 'waypoints', 'wave', got 'jump'",
    ),
    (
        "trajectory.segments[1].type",
        DELETE,
        "trajectory.segments[1].type: missing; expected one of 'waypoints', 'wave'",
    ),
    ("trajectory.segments[1].move_s", 0.0, "trajectory.segments[1].move_s: must be > 0, got 0.0"),
    (
        "trajectory.segments",
        3,
        "trajectory.segments: expected a list of tables, got 3",
    ),
    (
        "trajectory.max_speed_m_s",
        1.0,
        "trajectory.max_speed_m_s: unknown key; known keys: frame, kind, segments, start",
    ),
    (
        "effects.warp",
        {"enabled": True},
        "effects.warp: unknown key; known keys: bias_drift, cable, contact, creep, dropouts, "
        "gravity_tilt, sensor_gain, signal_filter, time_offset",
    ),
    ("effects.creep.enabled", "yes", "effects.creep.enabled: expected true or false, got 'yes'"),
    ("effects.creep.fraction", 2.0, "effects.creep.fraction: must be in [0, 0.5], got 2.0"),
    (
        "effects.contact.end_s",
        100.0,
        "effects.contact.end_s: must exceed start_s by at least twice ramp_s (and by more than 0)",
    ),
    (
        "colour",
        "red",
        "colour: unknown key; known keys: description, effects, mounts, name, payload, robot, "
        "sensor, tracker, trajectory, world",
    ),
    ("name", 5, "name: expected a string, got 5"),
]


@pytest.mark.parametrize(("path", "value", "message"), BAD_SCENARIOS)
def test_a_bad_scenario_gives_exactly_this_message(path: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(_edited(path, value))
    assert str(info.value) == message


def test_every_bad_value_of_a_scenario_is_reported_at_once() -> None:
    document = _edited("payload.weight_N", "heavy")
    document["sensor"]["nosie"] = [0.3] * 6
    document["trajectory"]["segments"][1]["move_s"] = 0.0
    document["effects"]["creep"]["fraction"] = 2.0
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(document)
    assert info.value.key == "payload.weight_N"  # the first, in the order of Scenario's fields
    assert str(info.value).split("\n  ") == [
        "invalid scenario:",
        "payload.weight_N: expected a number, got 'heavy'",
        "trajectory.segments[1].move_s: must be > 0, got 0.0",
        "sensor.nosie: unknown key (did you mean 'noise'?); known keys: counts_per_force, "
        "counts_per_torque, model, noise, offsets, ranges, rate_hz, temperature",
        "effects.creep.fraction: must be in [0, 0.5], got 2.0",
    ]


META_FILES = [
    (
        "[frames]\ntracker_to_base = [0, 0, 0]\n",
        "frames.tracker_to_base: unknown key (did you mean 'tmac_to_sensor'?); known keys: "
        "flange_to_sensor, gravity_in_tracker, tmac_to_sensor",
    ),
    ("frames = 3\n", "frames: expected a table, got 3"),
    (
        "[frames]\ntmac_to_sensor = { xyz = [0, 0], quat_wxyz = [1, 0, 0, 0] }\n",
        "frames.tmac_to_sensor.xyz: expected a list of 3 numbers, got [0, 0]",
    ),
    (
        "[frames]\nflange_to_sensor = { xyz = [0, 0, 0], quat_wxyz = [1, 0.1, 0, 0] }\n",
        "frames.flange_to_sensor: quat_wxyz is not of unit length (|norm - 1| = 0.00499 > 1e-3)",
    ),
    (
        "[frames]\nflange_to_sensor = { xyz = [0, 0, 0] }\n",
        "frames.flange_to_sensor.quat_wxyz: missing; it is required",
    ),
    (
        "[frames]\ntmac_to_sensor = [1, 0, 0, 0]\n",
        "frames.tmac_to_sensor: expected a table { xyz, quat_wxyz }, got [1, 0, 0, 0]",
    ),
    (
        "[frames]\ngravity_in_tracker = [0, 0, true]\n",
        "frames.gravity_in_tracker[2]: expected a number, got True",
    ),
    (
        "[frames]\ngravity_in_tracker = '0 0 -1'\n",
        "frames.gravity_in_tracker: expected a list of 3 numbers, got '0 0 -1'",
    ),
    (
        "[frames]\ngravity_in_tracker = [0, 0, -9.81]\n",
        "frames: gravity_in_tracker is not of unit length (|norm - 1| = 8.81 > 1e-3)",
    ),
    (
        "[frames]\ngravity_in_tracker = [0, 0, nan]\n",
        "frames.gravity_in_tracker[2]: expected a finite number, got nan",
    ),
    ("[frame]\n", "frame: unknown key (did you mean 'frames'?); known keys: frames, ft"),
    (
        "[ft]\nframe = 'flange'\n",
        "ft.frame: expected one of 'sensor', 'base', 'tracker', got 'flange'",
    ),
    (
        "[ft]\nframe = 'base'\npoint = [0, 0, 0]\n",
        "ft.point: unknown key; known keys: frame, moment_point",
    ),
    ("[ft]\nmoment_point = [0, 0]\n", "ft.moment_point: expected a list of 3 numbers, got [0, 0]"),
    (
        "[frames]\ngravity_in_tracker = [0, 0]\n[ft]\nframe = 'flange'\n",
        "invalid meta.toml:\n  frames.gravity_in_tracker: expected a list of 3 numbers, got [0, 0]"
        "\n  ft.frame: expected one of 'sensor', 'base', 'tracker', got 'flange'",
    ),
    (
        "[frames]\ntmac_to_sensor = { xyz = [0, nan, 0], quat_wxyz = [1, 0, 0, 0] }\n",
        "frames.tmac_to_sensor.xyz[1]: expected a finite number, got nan",
    ),
    (
        "[frames]\ntmac_to_sensor = { xyz = [0, 0, 0], quat_wxyz = 'x' }\n",
        "frames.tmac_to_sensor.quat_wxyz: expected a list of 4 numbers, got 'x'",
    ),
]


@pytest.mark.parametrize(("text", "message"), META_FILES)
def test_a_bad_meta_toml_gives_exactly_this_message(
    tmp_path: Path, text: str, message: str
) -> None:
    folder = dataset_folder(tmp_path, text)
    with pytest.raises(DatasetError) as info:
        read_dataset(folder)
    assert str(info.value) == f"{folder / 'meta.toml'}: {message}"


GOOD_META = (
    "[frames]\n"
    "tmac_to_sensor = { xyz = [0.1, -0.02, 0.3], quat_wxyz = [0.5, 0.5, -0.5, 0.5] }\n"
    "flange_to_sensor = { xyz = [0, 0, 0.045], quat_wxyz = [1, 0, 0, 0] }\n"
    "gravity_in_tracker = [0.0, 0.6, -0.8]\n"
    "[ft]\nframe = 'sensor'\nmoment_point = [0, 0, 0.2]\n"
)


def test_a_good_meta_toml_loads_to_its_golden_objects(tmp_path: Path) -> None:
    dataset = read_dataset(dataset_folder(tmp_path, GOOD_META))
    assert plain(dataset.meta) == golden("meta")
