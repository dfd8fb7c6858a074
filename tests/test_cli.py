"""The command line: each command is callable in-process and fails with a clear message."""

import argparse
import re
from pathlib import Path

import pytest

from ftbridge import __version__
from ftbridge.daemon.cli import build_parser, main


def test_filter_info_reports_the_trade_off(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["filter-info"]) == 0
    slow = capsys.readouterr().out
    assert "noise reduction" in slow
    assert "bandwidth -3 dB" in slow
    assert main(["filter-info", "--process-noise", "1e-3", "5e-2"]) == 0
    fast = capsys.readouterr().out

    def value(text: str, label: str) -> float:
        match = re.search(rf"^  {label}\s+([0-9.e+-]+)", text, re.MULTILINE)
        assert match is not None, text
        return float(match.group(1))

    # More process noise: a faster filter that removes less noise.
    assert value(fast, "rise time 10-90 %") < value(slow, "rise time 10-90 %")
    assert value(fast, "bandwidth -3 dB") > value(slow, "bandwidth -3 dB")
    assert value(fast, "noise reduction") > value(slow, "noise reduction")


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
    assert main(["filter-info", "--measurement-noise", "-1"]) == 1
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
