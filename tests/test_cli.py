"""The command line: each command is callable in-process and fails with a clear message."""

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ftbridge import __version__
from ftbridge.daemon.cli import build_parser, main
from ftbridge.daemon.lifeline import child_environment

pytestmark = pytest.mark.offline


def test_filter_info_reports_the_trade_off(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["filter-info"]) == 0
    slow = capsys.readouterr().out
    assert "noise reduction" in slow
    assert "bandwidth -3 dB" in slow
    assert main(["filter-info", "--process-variance", "1e-3", "5e-3"]) == 0
    fast = capsys.readouterr().out
    # More process noise: a faster filter that removes less noise.
    assert value_of(fast, "rise time 10-90 %") < value_of(slow, "rise time 10-90 %")
    assert value_of(fast, "bandwidth -3 dB") > value_of(slow, "bandwidth -3 dB")
    assert value_of(fast, "noise reduction") > value_of(slow, "noise reduction")


def value_of(text: str, label: str) -> float:
    match = re.search(rf"^  {label}\s+([0-9.e+-]+)", text, re.MULTILINE)
    assert match is not None, text
    return float(match.group(1))


def test_filter_info_shows_the_papers_filter_by_default(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # Q = diag(1e-4, 5e-4), R = 0.1 at 1000 Hz: the paper's variances.
    assert main(["filter-info"]) == 0
    out = capsys.readouterr().out
    assert "Q = diag(value, rate) = (0.0001, 0.0005)" in out
    assert "steady-state gain   K = (0.03322, 0.06953 1/s)" in out
    assert value_of(out, "rise time 10-90 %") == pytest.approx(56.1, abs=0.1)
    assert value_of(out, "bandwidth -3 dB") == pytest.approx(5.70, abs=0.01)


def test_filter_info_of_the_continuous_model_at_two_rates(
    capsys: pytest.CaptureFixture[str],
) -> None:
    rise = []
    for rate in ("1000", "7000"):
        assert main(["filter-info", "--model", "continuous", "--rate-hz", rate]) == 0
        out = capsys.readouterr().out
        assert f"continuous model at {rate} Hz" in out
        rise.append(value_of(out, "rise time 10-90 %"))
    assert rise[1] == pytest.approx(rise[0], rel=0.01)


def test_filter_info_shows_force_and_torque_channels_when_they_differ(
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = ["--process-variance", "1e-4", "1e-4", "--torque-process-variance", "5e-4", "5e-4"]
    assert main(["filter-info", *args]) == 0
    force, torque = capsys.readouterr().out.split("torque channels (Tx, Ty, Tz):")
    assert force.startswith("force channels (Fx, Fy, Fz):")
    assert value_of(torque, "rise time 10-90 %") < value_of(force, "rise time 10-90 %")


def test_filter_info_reads_the_old_standard_deviation_options_as_their_squares(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["filter-info", "--process-noise", "1e-2", "2e-2"]) == 0
    captured = capsys.readouterr()
    assert "Q = diag(value, rate) = (0.0001, 0.0004)" in captured.out
    assert "--process-noise is deprecated" in captured.err
    assert "read as --process-variance 0.0001 0.0004" in captured.err


def test_filter_info_reads_the_config_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "ftbridge.toml"
    cfg.write_text("[filter]\nrate_hz = 7000\n")
    assert main(["filter-info", "--config", str(cfg)]) == 0
    assert "at 7000 Hz" in capsys.readouterr().out


def test_bad_values_are_errors_not_tracebacks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["filter-info", "--measurement-variance", "-1"]) == 1
    assert "ftbridge filter-info: error: filter:" in capsys.readouterr().err
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[filter]\nrate = 1\n")
    assert main(["filter-info", "--config", str(cfg)]) == 1
    assert "filter.rate: unknown key (did you mean 'rate_hz'?)" in capsys.readouterr().err


def test_demo_refuses_bad_options_before_starting_anything(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["demo", "--duration", "-1"]) == 1
    assert "--duration: expected seconds > 0" in capsys.readouterr().err


def test_version_answers(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["--version"])
    assert exited.value.code == 0
    assert capsys.readouterr().out == f"ftbridge {__version__}\n"


def test_no_help_text_names_a_document_an_installed_package_lacks() -> None:
    # A wheel holds no documents: neither the repository's docs/ folder nor the files
    # outside the repository that these names stood for before it had one.
    documents = r"\b(?:DATASET|PROTOCOLS|ARCHITECTURE)\.md|\.\./|docs/"
    parser = build_parser()
    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    texts = [parser.format_help(), *(p.format_help() for p in commands.choices.values())]
    named = [m for text in texts for m in re.findall(documents, text)]
    assert not named, named


def test_a_core_the_environment_misnames_is_refused_by_every_command() -> None:
    # read when the package is imported: a process of its own for each value
    ftbridge = str(Path(sys.executable).with_name("ftbridge"))
    done = {
        value: subprocess.run(
            [ftbridge, "filter-info"],
            env={**child_environment(), "FTBRIDGE_CORE": value},
            capture_output=True,
            text=True,
            timeout=60,
        )
        for value in ("Python", "compiled", "python")
    }
    assert done["Python"].returncode == 1
    assert "FTBRIDGE_CORE='Python': use python, compiled, or leave it unset" in (
        done["Python"].stderr
    )
    assert done["compiled"].returncode == done["python"].returncode == 0
