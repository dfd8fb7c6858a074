"""Configuration: typed sections, every fault reported with its key, before any I/O."""

from pathlib import Path

import pytest

from ftbridge.daemon.config import Config, FilterConfig, load_config, parse_config
from ftbridge.errors import ConfigError, FtBridgeError


def test_empty_file_gives_the_defaults() -> None:
    assert parse_config("") == Config()


def test_values_are_typed() -> None:
    cfg = parse_config(
        """
        [cell]
        name = "wing-3"
        [filter]
        rate_hz = 7000          # an integer is accepted where a number is expected
        process_noise = [2e-4, 1e-3]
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
    assert cfg.filter == FilterConfig(7000.0, (2e-4, 1e-3), 0.1, False)
    assert isinstance(cfg.filter.rate_hz, float)
    assert cfg.state.dir == Path("/tmp/ftb")
    assert cfg.output.encoding == "json"
    assert cfg.zenoh == {"mode": "client"}


def test_every_fault_is_reported_with_its_key() -> None:
    text = """
        [filter]
        rate_hz = "fast"
        procss_noise = [1, 2]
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
    assert "filter.procss_noise: unknown key (did you mean 'process_noise'?)" in message
    assert "output.encoding: expected one of 'protobuf', 'json', got 'xml'" in message
    assert "cell: name must be a non-empty zenoh key chunk" in message


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("[filter]\nprocess_noise = [1e-4]", "filter.process_noise: expected a list of 2 values"),
        ("[filter]\nprocess_noise = [1e-4, true]", "filter.process_noise[1]: expected a number"),
        ("[filter]\nmeasurement_noise = -0.1", "filter: rate_hz, process_noise and"),
        ("[filter]\nsteady_state = 1", "filter.steady_state: expected true or false, got 1"),
        ("filter = 3", "filter: expected a table, got 3"),
        ("[state]\ndir = 5", "state.dir: expected a path string"),
        ("[nonsense]\n", "nonsense: unknown key"),
        ("[services]\nidentify_history_s = 0", "services: identify_history_s must be a positive"),
        ("[realtime]\npriority = 100", "realtime: priority must be 0 (off) to 99, got 100"),
        ("[realtime]\npriority = 2.5", "realtime.priority: expected an integer"),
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
    params = parse_config("[filter]\nrate_hz = 7000\nmeasurement_noise = 0.2").filter
    kalman = params.kalman_params()
    assert kalman.rate_hz == 7000.0
    assert kalman.measurement_noise == 0.2
    assert kalman.process_noise == (1e-4, 5e-4)
