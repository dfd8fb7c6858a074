"""The package under test is the installed distribution, with every layer importable."""

import importlib
import importlib.metadata
import shutil
import sysconfig
from pathlib import Path

import pytest

import ftbridge
from ftbridge import sample_core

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


def test_where_the_compiled_core_can_be_built_it_is_installed() -> None:
    # The extension is optional so that the package installs without a compiler; a C
    # error in it then leaves it out silently, and every test of it skips: here that fails.
    headers = Path(sysconfig.get_paths()["include"]) / "Python.h"
    compiler = shutil.which(sysconfig.get_config_var("CC").split()[0]) or shutil.which("cc")
    if compiler is None or not headers.is_file():
        pytest.skip("no C compiler or Python headers: the Python path is what installs")
    assert sample_core.available(), sample_core.UNAVAILABLE_REASON
