"""Configuration: typed sections, every fault reported with its key, before any I/O."""

from pathlib import Path
from typing import get_args, get_type_hints

import pytest

from ftbridge.daemon.config import Config, FilterConfig, SensorConfig, load_config, parse_config
from ftbridge.daemon.runtime.transports import FT_TRANSPORTS
from ftbridge.errors import ConfigError, FtBridgeError
from ftbridge.estimator.kalman import ContinuousKalmanParams, KalmanParams

pytestmark = pytest.mark.offline


def test_empty_file_gives_the_defaults() -> None:
    assert parse_config("") == Config()


def test_values_are_typed() -> None:
    cfg = parse_config(
        """
        [cell]
        name = "wing-3"
        [filter]
        rate_hz = 7000          # an integer is accepted where a number is expected
        process_variance = [2e-4, 1e-3]
        steady_state = false
        [state]
        dir = "/tmp/ftb"
        [output]
        encoding = "json"
        [zenoh]
        mode = "client"
        """
    )
    assert cfg.cell.name == "wing-3"
    assert cfg.filter == FilterConfig(7000.0, process_variance=(2e-4, 1e-3), steady_state=False)
    assert isinstance(cfg.filter.rate_hz, float)
    assert cfg.state.dir == Path("/tmp/ftb")
    assert cfg.output.encoding == "json"
    assert cfg.zenoh == {"mode": "client"}


def test_every_fault_is_reported_with_its_key() -> None:
    text = """
        [filter]
        rate_hz = "fast"
        procss_variance = [1, 2]
        [output]
        encoding = "xml"
        [cell]
        name = "a/b"
        """
    with pytest.raises(ConfigError) as info:
        parse_config(text, "ftbridge.toml")
    message = str(info.value)
    assert message.startswith("ftbridge.toml: invalid configuration")
    assert "filter.rate_hz: expected a number, got 'fast'" in message
    assert "filter.procss_variance: unknown key (did you mean 'process_variance'?)" in message
    assert "output.encoding: expected one of 'protobuf', 'json', got 'xml'" in message
    assert "cell: name must be a non-empty zenoh key chunk" in message


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (
            "[filter]\nprocess_variance = [1e-4]",
            "filter.process_variance: expected a list of 2 numbers",
        ),
        (
            "[filter]\nprocess_variance = [1e-4, true]",
            "filter.process_variance[1]: expected a number",
        ),
        ("[filter]\nmeasurement_variance = -0.1", "filter: measurement_variance must be positive"),
        (
            "[filter]\ntorque_process_density = [0.1, 0.0]\nmodel = 'continuous'",
            "filter: torque_process_density must be [value >= 0, rate > 0], got [0.1, 0.0]",
        ),
        ("[filter]\nrate_hz = 0", "filter: rate_hz must be positive"),
        (
            "[filter]\nmodel = 'discrete'",
            "filter.model: expected one of 'per_sample', 'continuous'",
        ),
        (
            "[filter]\nprocess_density = [0.1, 0.5]",
            "filter: process_density: not read with model = 'per_sample'",
        ),
        (
            "[filter]\nmodel = 'continuous'\nmeasurement_variance = 0.1",
            "filter: measurement_variance: not read with model = 'continuous'",
        ),
        (
            "[filter]\nprocess_noise = [1e-2, 2e-2]\nprocess_variance = [1e-4, 5e-4]",
            "filter.process_noise: replaced by filter.process_variance; remove process_noise",
        ),
        ("[filter]\nmeasurement_noise = 'x'", "filter.measurement_noise: expected a number"),
        ("[filter]\nsteady_state = 1", "filter.steady_state: expected true or false, got 1"),
        ("filter = 3", "filter: expected a table, got 3"),
        ("[state]\ndir = 5", "state.dir: expected a path string"),
        ("[nonsense]\n", "nonsense: unknown key"),
        ("[services]\nidentify_history_s = 0", "services: identify_history_s must be a positive"),
        ("[realtime]\npriority = 100", "realtime: priority must be 0 (off) to 99, got 100"),
        ("[realtime]\npriority = 2.5", "realtime.priority: expected an integer"),
        ("[output]\nbatch_window_ms = -0.1", "output: batch_window_ms must be 0 to 10, got -0.1"),
        ("[output]\nbatch_window_ms = 11", "output: batch_window_ms must be 0 to 10, got 11"),
        ("[output]\nbatch_window_ms = nan", "output.batch_window_ms"),
        ("[cell\n", "not valid TOML"),
    ],
)
def test_single_faults(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=r".") as info:
        parse_config(text)
    assert fragment in str(info.value)


def test_config_errors_belong_to_the_exception_tree() -> None:
    with pytest.raises(FtBridgeError):
        parse_config("[cell]\nname = ''")
    with pytest.raises(ValueError, match="name must be"):
        parse_config("[cell]\nname = ''")


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read configuration file"):
        load_config(tmp_path / "absent.toml")


def test_load_config_reads_a_file(tmp_path: Path) -> None:
    path = tmp_path / "ftbridge.toml"
    path.write_text('[cell]\nname = "c7"\n', encoding="utf-8")
    assert load_config(path).cell.name == "c7"


def test_filter_section_maps_onto_the_estimator_parameters() -> None:
    params = parse_config("[filter]\nrate_hz = 7000\nmeasurement_variance = 0.2").filter
    assert params.kalman_params() == KalmanParams(7000.0, (1e-4, 5e-4), 0.2)


def test_the_default_filter_is_the_papers_variances() -> None:
    # Q = diag(1e-4, 5e-4), R = 0.1 at 1000 Hz: the paper's numbers, as variances.
    assert Config().filter.kalman_params() == KalmanParams(1000.0, (1e-4, 5e-4), 0.1)
    cfg = parse_config("[filter]\nmodel = 'continuous'\nrate_hz = 7000").filter
    assert cfg.kalman_params() == ContinuousKalmanParams(7000.0, (0.1, 0.5), 1e-4)


def test_the_torque_channels_may_have_their_own_process_noise() -> None:
    # The other reading of the paper: 1e-4 on the force channels, 5e-4 on the torque.
    text = "[filter]\nprocess_variance = [1e-4, 1e-4]\ntorque_process_variance = [5e-4, 5e-4]"
    params = parse_config(text).filter.kalman_params()
    assert isinstance(params, KalmanParams)
    assert params.channel_process_variance() == ((1e-4, 1e-4),) * 3 + ((5e-4, 5e-4),) * 3
    text = "[filter]\nmodel = 'continuous'\ntorque_process_density = [0.5, 0.5]"
    continuous = parse_config(text).filter.kalman_params()
    assert isinstance(continuous, ContinuousKalmanParams)
    assert continuous.channel_process_density() == ((0.1, 0.5),) * 3 + ((0.5, 0.5),) * 3


def test_the_old_standard_deviation_keys_are_read_as_their_variances_with_a_warning() -> None:
    # process_noise and measurement_noise held standard deviations: Q = diag(s1^2, s2^2).
    text = "[filter]\nprocess_noise = [1e-4, 5e-4]\nmeasurement_noise = 0.1"
    with pytest.warns(FutureWarning) as caught:
        params = parse_config(text, "old.toml").filter.kalman_params()
    assert params == KalmanParams(1000.0, (1e-4**2, 5e-4**2), 0.1**2)  # the filter it gave
    messages = [str(w.message) for w in caught]
    assert len(messages) == 2
    assert messages[0].startswith("old.toml: filter.process_noise is deprecated")
    assert "filter.process_variance = [1e-08, 2.5e-07]" in messages[0]
    assert "filter.measurement_variance = 0.01," in messages[1]


def test_every_sensor_transport_has_a_driver_factory() -> None:
    """The registry and the configuration's choices name the same transports."""
    assert set(FT_TRANSPORTS) == set(get_args(get_type_hints(SensorConfig)["transport"]))
