"""The package under test is the installed distribution, with every layer importable."""

import importlib
import importlib.metadata

import pytest

import ftbridge

pytestmark = pytest.mark.offline


def test_installed_version_matches_package() -> None:
    assert importlib.metadata.version("ftbridge") == ftbridge.__version__


@pytest.mark.parametrize("layer", ["daemon", "drivers", "estimator", "sim_devices"])
def test_every_layer_imports_under_the_ftbridge_root(layer: str) -> None:
    module = importlib.import_module(f"ftbridge.{layer}")
    assert module.__name__ == f"ftbridge.{layer}"


def test_console_script_entry_point_is_declared() -> None:
    scripts = importlib.metadata.entry_points(group="console_scripts")
    (entry,) = [ep for ep in scripts if ep.name == "ftbridge"]
    assert entry.value == "ftbridge.daemon.cli:main"
