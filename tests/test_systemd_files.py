"""The shipped deployment files keep their promises.

``systemd/ftbridge.service`` and ``ftbridge@.service`` carry the directives the daemon
relies on (notify, watchdog, restart, unprivileged user, state and configuration
directories, hardening that leaves UDP/TCP/CAN and realtime scheduling) and pass
``systemd-analyze verify``; the example ``ftbridge.toml`` and each of its commented
examples load; and the access control it and ``zenoh-router.json5`` show does what their
comments say, over real mutual-TLS zenoh sessions (certificates made with openssl).
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path
from typing import Any

import pytest
import zenoh

from ftbridge.daemon.config import Config, config_from_dict, load_config
from ftbridge.daemon.runtime.zenoh_session import (
    DEFAULT_LISTEN,
    SAFE_DEFAULTS,
    build_config,
    listen_locators,
    open_session,
)

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "systemd"
EXAMPLE_CONFIG = SYSTEMD / "ftbridge.toml"
ROUTER_CONFIG = SYSTEMD / "zenoh-router.json5"
UNIT_NAMES = ("ftbridge.service", "ftbridge@.service")
SERVICES = ("tare", "identify", "calibration", "status")

SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (Debian package: systemd)"
)
OPENSSL = shutil.which("openssl")
needs_openssl = pytest.mark.skipif(
    OPENSSL is None, reason="openssl is not installed: no certificates for the TLS sessions"
)

Unit = dict[str, list[tuple[str, str]]]


# --- unit files ------------------------------------------------------------------------


def read_unit(path: Path) -> Unit:
    """Sections of a unit file as lists of (key, value), repeated keys kept in order."""
    sections: Unit = {}
    current: list[tuple[str, str]] | None = None
    for number, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        assert not line.endswith("\\"), f"{path.name}:{number}: keep directives on one line"
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}:{number}: not a KEY=VALUE line: {raw!r}"
        assert current is not None, f"{path.name}:{number}: directive outside a section"
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: Unit, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def value(unit: Unit, section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, f"[{section}] {key}= is set {len(found)} times, expected once"
    return found[0]


def seconds(timespan: str) -> float:
    """A systemd time span of the forms this project uses: ``5``, ``5s``, ``500ms``, ``2min``."""
    match = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|min)?", timespan)
    assert match, f"unexpected time span {timespan!r}"
    scale = {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[match[2]]
    return float(match[1]) * scale


@pytest.fixture(params=UNIT_NAMES)
def unit(request: pytest.FixtureRequest) -> Unit:
    return read_unit(SYSTEMD / request.param)


def test_the_service_notifies_and_is_watched(unit: Unit) -> None:
    assert value(unit, "Service", "Type") == "notify"
    assert value(unit, "Service", "NotifyAccess") == "main"
    assert 1.0 <= seconds(value(unit, "Service", "WatchdogSec")) <= 30.0
    assert value(unit, "Service", "Restart") == "on-failure"
    assert seconds(value(unit, "Service", "RestartSec")) > 0.0
    assert "PYTHONFAULTHANDLER=1" in value(unit, "Service", "Environment").split()
    assert value(unit, "Install", "WantedBy") == "multi-user.target"


def test_the_service_runs_unprivileged_in_its_own_directories(unit: Unit) -> None:
    assert value(unit, "Service", "DynamicUser") == "yes"
    assert value(unit, "Service", "ConfigurationDirectory") == "ftbridge"
    assert value(unit, "Service", "StateDirectory").split("/")[0] == "ftbridge"
    assert not values(unit, "Service", "User")
    program, command, option, config = value(unit, "Service", "ExecStart").split()
    assert Path(program).is_absolute()
    assert Path(program).name == "ftbridge"
    assert (command, option) == ("run", "--config")
    assert config.startswith("${CONFIGURATION_DIRECTORY}/")


def test_the_hardening_leaves_the_cell_networks_and_realtime(unit: Unit) -> None:
    for key, expected in {
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "NoNewPrivileges": "yes",
        "CapabilityBoundingSet": "",
        "AmbientCapabilities": "",
        "LockPersonality": "yes",
        "MemoryDenyWriteExecute": "yes",
        "RestrictRealtime": "no",
        "SystemCallArchitectures": "native",
    }.items():
        assert value(unit, "Service", key) == expected, key
    families = set(value(unit, "Service", "RestrictAddressFamilies").split())
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"}
    assert int(value(unit, "Service", "LimitRTPRIO")) > 0
    filters = values(unit, "Service", "SystemCallFilter")
    assert "@system-service" in filters
    assert not [f for f in filters if f.startswith("~") and "@resources" in f]
    assert not values(unit, "Service", "PrivateNetwork")


def test_the_template_is_the_service_with_a_cell_per_instance() -> None:
    plain = read_unit(SYSTEMD / "ftbridge.service")
    template = read_unit(SYSTEMD / "ftbridge@.service")
    per_instance = {
        ("Unit", "Description"),
        ("Service", "ExecStart"),
        ("Service", "StateDirectory"),
    }

    def shared(unit: Unit) -> dict[str, list[tuple[str, str]]]:
        return {s: [kv for kv in kvs if (s, kv[0]) not in per_instance] for s, kvs in unit.items()}

    assert shared(template) == shared(plain)
    assert "%i" in value(template, "Unit", "Description")
    assert value(template, "Service", "StateDirectory") == "ftbridge/%i"
    assert value(template, "Service", "ExecStart") == value(plain, "Service", "ExecStart").replace(
        "/ftbridge.toml", "/%i.toml"
    )


def test_the_example_config_is_where_the_unit_reads_it() -> None:
    plain = read_unit(SYSTEMD / "ftbridge.service")
    config_dir = Path("/etc") / value(plain, "Service", "ConfigurationDirectory")
    config_path = value(plain, "Service", "ExecStart").split()[-1]
    config_path = config_path.replace("${CONFIGURATION_DIRECTORY}", str(config_dir))
    assert EXAMPLE_CONFIG.read_text(encoding="utf-8").startswith(f"# {config_path} ")
    state_dir = Path("/var/lib") / value(plain, "Service", "StateDirectory")
    assert load_config(EXAMPLE_CONFIG).state.dir == state_dir


# --- systemd-analyze -------------------------------------------------------------------


def _system_unit_dir() -> Path:
    for candidate in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")):
        if candidate.is_dir():
            return candidate
    pytest.skip("no system unit directory to verify against")


@pytest.fixture
def unit_root(tmp_path: Path) -> Path:
    """A root directory for ``systemd-analyze --root``: the system's units, ours, and a
    stand-in for the ExecStart program (verify checks that it is executable)."""
    root = tmp_path / "root"
    system_units = root / "usr/lib/systemd/system"
    system_units.mkdir(parents=True)
    for path in _system_unit_dir().iterdir():
        if path.is_file() and not path.is_symlink():
            shutil.copy(path, system_units / path.name)
    ours = root / "etc/systemd/system"
    ours.mkdir(parents=True)
    for name in UNIT_NAMES:
        shutil.copy(SYSTEMD / name, ours / name)
    program = value(read_unit(SYSTEMD / "ftbridge.service"), "Service", "ExecStart").split()[0]
    stand_in = root / program.lstrip("/")
    stand_in.parent.mkdir(parents=True)
    stand_in.write_text("#!/bin/sh\n")
    stand_in.chmod(0o755)
    return root


def analyze(root: Path, *arguments: str) -> subprocess.CompletedProcess[str]:
    assert SYSTEMD_ANALYZE is not None
    command = [SYSTEMD_ANALYZE, *arguments[:1], f"--root={root}", *arguments[1:]]
    return subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)


def complaints_about_ours(result: subprocess.CompletedProcess[str]) -> list[str]:
    # verify exits 0 on unknown keys and unparsable values: its warnings are the verdict.
    return [line for line in result.stderr.splitlines() if "ftbridge" in line]


@needs_systemd_analyze
def test_systemd_analyze_verify_accepts_both_units(unit_root: Path) -> None:
    result = analyze(unit_root, "verify", "ftbridge.service", "ftbridge@cell1.service")
    assert result.returncode == 0, result.stderr
    assert complaints_about_ours(result) == []


@needs_systemd_analyze
def test_systemd_analyze_verify_would_catch_a_bad_directive(unit_root: Path) -> None:
    path = unit_root / "etc/systemd/system/ftbridge.service"
    text = path.read_text(encoding="utf-8")
    path.write_text(text.replace("ProtectSystem=strict", "ProtectSystem=strictly\nWatchDogSec=5"))
    complaints = complaints_about_ours(analyze(unit_root, "verify", "ftbridge.service"))
    assert len(complaints) == 2, complaints
    assert "protect system" in complaints[0]
    assert "Unknown key 'WatchDogSec'" in complaints[1]


@needs_systemd_analyze
def test_the_readme_drop_in_is_valid(unit_root: Path) -> None:
    (drop_in,) = re.findall(r"```ini\n(.*?)```", (SYSTEMD / "README.md").read_text(), re.S)
    for program in re.findall(r"^ExecStart=(/\S+)", drop_in, re.M):
        stand_in = unit_root / program.lstrip("/")
        stand_in.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(unit_root / "opt/ftbridge/bin/ftbridge", stand_in)
    folder = unit_root / "etc/systemd/system/ftbridge.service.d"
    folder.mkdir()
    (folder / "override.conf").write_text(drop_in)
    result = analyze(unit_root, "verify", "ftbridge.service")
    assert result.returncode == 0, result.stderr
    assert complaints_about_ours(result) == []


@needs_systemd_analyze
@pytest.mark.parametrize("name", ["ftbridge.service", "ftbridge@cell1.service"])
def test_the_exposure_stays_low(unit_root: Path, name: str) -> None:
    # --threshold=20: exit non-zero above an exposure of 2.0 (0 = locked down, 10 = none).
    result = analyze(unit_root, "security", "--offline=true", "--threshold=20", name)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d)", result.stdout)
    assert match, result.stdout[-2000:] + result.stderr
    assert result.returncode == 0, f"exposure {match[1]} > 2.0"
    assert float(match[1]) <= 2.0


# --- the example configuration ---------------------------------------------------------


def example_blocks(text: str) -> dict[str, str]:
    """Each ``# >>> example: NAME`` .. ``# <<< example: NAME`` block with one '#' removed
    from each line, as the file tells the reader to."""
    blocks: dict[str, str] = {}
    name: str | None = None
    lines: list[str] = []
    for line in text.splitlines():
        if start := re.fullmatch(r"# >>> example: (\S+)", line):
            assert name is None, f"example {start[1]} starts inside example {name}"
            name, lines = start[1], []
        elif end := re.fullmatch(r"# <<< example: (\S+)", line):
            assert name is not None, f"example {end[1]} ends but never started"
            assert end[1] == name, f"example {name} ends as {end[1]}"
            blocks[name] = "\n".join(lines) + "\n"
            name = None
        elif name is not None:
            assert line.startswith("#"), f"example {name} has an uncommented line {line!r}"
            lines.append(line[1:])
    assert name is None, f"example {name} is not closed"
    return blocks


def zenoh_paths(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a/b": 1}``: the zenoh config paths a table sets."""
    paths: dict[str, Any] = {}
    for key, item in table.items():
        path = f"{prefix}/{key}" if prefix else key
        if isinstance(item, Mapping):
            paths.update(zenoh_paths(item, path))
        else:
            paths[path] = item
    return paths


EXAMPLE_TEXT = EXAMPLE_CONFIG.read_text(encoding="utf-8")
EXAMPLES = example_blocks(EXAMPLE_TEXT)
ZENOH_EXAMPLES = ("tls-acl", "router", "router-client")


def with_zenoh_example(name: str) -> Config:
    """The example file with its [zenoh] table replaced by example ``name``."""
    table = tomllib.loads(EXAMPLE_TEXT)
    replacement = tomllib.loads(EXAMPLES[name])
    assert set(replacement) == {"zenoh"}, f"example {name} must be one [zenoh] table"
    table["zenoh"] = replacement["zenoh"]
    return config_from_dict(table)


def test_the_example_config_loads_with_the_defaults_spelled_out() -> None:
    config = load_config(EXAMPLE_CONFIG)
    defaults = Config()
    for section in (f for f in vars(defaults) if f not in ("zenoh", "realtime", "filter")):
        assert getattr(config, section) == getattr(defaults, section), section
    # [filter] spells out the values its keys leave to the paper when omitted.
    assert config.filter.kalman_params() == defaults.filter.kalman_params()
    assert config.filter.steady_state == defaults.filter.steady_state
    # The one deliberate difference: the service runs under SCHED_FIFO, within its units'
    # LimitRTPRIO (the daemon alone, outside systemd, keeps the normal scheduler).
    assert defaults.realtime.priority == 0
    for name in UNIT_NAMES:
        limit = int(value(read_unit(SYSTEMD / name), "Service", "LimitRTPRIO"))
        assert 0 < config.realtime.priority <= limit, name
    # The active [zenoh] table is exactly the daemon's own defaults.
    expected = {**SAFE_DEFAULTS, "listen/endpoints": [DEFAULT_LISTEN]}
    assert zenoh_paths(config.zenoh) == expected
    zenoh_config = build_config(config.zenoh)
    assert json.loads(zenoh_config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zenoh_config.get_json("listen/endpoints")) == [DEFAULT_LISTEN]


def test_the_example_config_has_its_examples() -> None:
    assert set(EXAMPLES) == {"devices", *ZENOH_EXAMPLES}


def test_the_device_example_loads_with_every_value_it_shows() -> None:
    shown = tomllib.loads(EXAMPLES["devices"])
    config = config_from_dict({**tomllib.loads(EXAMPLE_TEXT), **shown})
    for section, table in shown.items():
        for key, expected in table.items():
            assert getattr(getattr(config, section), key) == expected, f"{section}.{key}"


@pytest.mark.parametrize("name", ZENOH_EXAMPLES)
def test_zenoh_accepts_each_zenoh_example(name: str) -> None:
    config = with_zenoh_example(name)
    paths = zenoh_paths(config.zenoh)
    assert paths["scouting/multicast/enabled"] is False
    for endpoint in paths["listen/endpoints"] + paths.get("connect/endpoints", []):
        assert not re.search(r"/(0\.0\.0\.0|\[::\]):", endpoint), f"wildcard address {endpoint}"
    build_config(config.zenoh)


@pytest.mark.parametrize("name", ZENOH_EXAMPLES)
def test_the_tls_key_is_the_credential_the_unit_names(name: str) -> None:
    key = with_zenoh_example(name).zenoh["transport"]["link"]["tls"]
    (key_path,) = [v for k, v in key.items() if k.endswith("_private_key")]
    credential = re.fullmatch(r"/run/credentials/ftbridge\.service/([\w-]+)", key_path)
    assert credential, key_path
    unit_text = (SYSTEMD / "ftbridge.service").read_text(encoding="utf-8")
    assert f"#LoadCredential={credential[1]}:" in unit_text


def test_zenoh_accepts_the_router_config() -> None:
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    endpoints = json.loads(config.get_json("listen/endpoints"))
    assert endpoints
    for endpoint in endpoints:
        assert not re.search(r"/(0\.0\.0\.0|\[::\]):", endpoint), f"wildcard address {endpoint}"
    assert json.loads(config.get_json("access_control/enabled")) is True


# --- access control over mutual TLS ----------------------------------------------------

CELL, OPERATOR, VIEWER, ROUTER, OTHER_CELL = (
    "ftbridge-cell1",
    "ftbridge-operator",
    "ftbridge-viewer",
    "zenoh-router",
    "ftbridge-cell2",
)


def _openssl(*arguments: str, cwd: Path) -> None:
    assert OPENSSL is not None
    subprocess.run([OPENSSL, *arguments], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA and a certificate per common name, valid for localhost and 127.0.0.1."""
    folder = tmp_path_factory.mktemp("pki")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    _openssl(
        *("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2"),
        *("-subj", "/CN=ftbridge-test-ca", "-addext", "basicConstraints=critical,CA:TRUE"),
        *("-addext", "keyUsage=critical,keyCertSign,cRLSign"),
        cwd=folder,
    )
    (folder / "leaf.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
        "basicConstraints=CA:FALSE\n"
    )
    for name in (CELL, OPERATOR, VIEWER, ROUTER, OTHER_CELL):
        _openssl(
            *("req", "-new", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr"),
            *("-subj", f"/CN={name}"),
            cwd=folder,
        )
        _openssl(
            *("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key"),
            *("-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "leaf.cnf"),
            cwd=folder,
        )
    return folder


def tls_files(pki: Path, name: str, side: str) -> dict[str, Any]:
    """The [zenoh.transport.link.tls] entries of ``name`` as a ``listen`` or ``connect`` side."""
    return {
        "root_ca_certificate": str(pki / "ca.pem"),
        f"{side}_certificate": str(pki / f"{name}.pem"),
        f"{side}_private_key": str(pki / f"{name}.key"),
        "enable_mtls": True,
    }


def tls_client(stack: contextlib.ExitStack, pki: Path, name: str, locators: list[str]) -> Any:
    user = {
        "mode": "client",
        "listen": {"endpoints": []},
        "connect": {"endpoints": locators},
        "transport": {"link": {"tls": tls_files(pki, name, "connect")}},
    }
    return stack.enter_context(contextlib.closing(open_session(user)))


def answer_with(payload: bytes) -> Callable[[Any], None]:
    def answer(query: Any) -> None:
        query.reply(query.key_expr, payload)

    return answer


def serve_cell(stack: contextlib.ExitStack, session: Any, cell: str) -> Any:
    """Stand in for a daemon: the four services (each answers its name), the liveliness
    token and the compensated-wrench publisher; returns the publisher."""
    for service in SERVICES:
        queryable = session.declare_queryable(
            f"ftbridge/{cell}/srv/{service}", answer_with(service.encode())
        )
        stack.callback(queryable.undeclare)
    token = session.liveliness().declare_token(f"ftbridge/{cell}/alive")
    stack.callback(token.undeclare)
    publisher = session.declare_publisher(f"ftbridge/{cell}/wrench/compensated")
    stack.callback(publisher.undeclare)
    return publisher


def answered(session: Any, cell: str) -> set[str]:
    """The services of ``cell`` that answered ``session``'s queries."""
    return {
        service
        for service in SERVICES
        if any(r.ok is not None for r in session.get(f"ftbridge/{cell}/srv/{service}", timeout=2))
    }


def eventually(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def receives(
    stack: contextlib.ExitStack,
    reader: Any,
    key: str,
    put: Callable[[bytes], None],
    payload: bytes,
) -> bool:
    """Whether ``payload``, published again and again by ``put``, reaches a subscriber of
    ``reader`` on ``key`` (other samples on the key do not count)."""
    subscriber = reader.declare_subscriber(key)
    stack.callback(subscriber.undeclare)

    def arrived() -> bool:
        put(payload)
        while (sample := subscriber.try_recv()) is not None:
            if sample.payload.to_bytes() == payload:
                return True
        return False

    return eventually(arrived, timeout_s=1.5)


def alive_cells(session: Any) -> list[str]:
    replies = session.liveliness().get("ftbridge/*/alive", timeout=2)
    return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)


def direct_cell(stack: contextlib.ExitStack, pki: Path, acl: bool) -> tuple[Any, list[str]]:
    """A cell configured as the "tls-acl" example, on 127.0.0.1 with the test's files."""
    user = with_zenoh_example("tls-acl").zenoh
    user["listen"]["endpoints"] = ["tls/127.0.0.1:0"]
    user["transport"]["link"]["tls"] = tls_files(pki, CELL, "listen")
    user["access_control"]["enabled"] = acl
    session = stack.enter_context(contextlib.closing(open_session(user)))
    return session, listen_locators(session)


@needs_openssl
def test_the_direct_acl_example_lets_only_the_operator_call_the_services(pki: Path) -> None:
    with contextlib.ExitStack() as stack:
        cell, locators = direct_cell(stack, pki, acl=True)
        publisher = serve_cell(stack, cell, "cell1")
        operator = tls_client(stack, pki, OPERATOR, locators)
        viewer = tls_client(stack, pki, VIEWER, locators)
        assert eventually(lambda: "status" in answered(viewer, "cell1"))
        assert answered(operator, "cell1") == set(SERVICES)
        assert answered(viewer, "cell1") == {"status"}
        # A wider key does not slip past: it is not inside any allowed key.
        assert not [r for r in viewer.get("ftbridge/**", timeout=2) if r.ok is not None]
        for reader in (operator, viewer):
            key = "ftbridge/cell1/wrench/**"
            assert receives(stack, reader, key, publisher.put, b"wrench")
            assert alive_cells(reader) == ["ftbridge/cell1/alive"]


@needs_openssl
def test_without_the_acl_the_viewer_could_tare(pki: Path) -> None:
    with contextlib.ExitStack() as stack:
        cell, locators = direct_cell(stack, pki, acl=False)
        serve_cell(stack, cell, "cell1")
        viewer = tls_client(stack, pki, VIEWER, locators)
        assert eventually(lambda: answered(viewer, "cell1") == set(SERVICES))


@needs_openssl
def test_the_router_acl_separates_cells_operators_and_anyone(pki: Path) -> None:
    with contextlib.ExitStack() as stack:
        router_config = zenoh.Config.from_file(str(ROUTER_CONFIG))
        overrides = {
            "listen/endpoints": ["tls/127.0.0.1:0"],
            "transport/link/tls": tls_files(pki, ROUTER, "listen"),
            "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
        }
        for path, setting in overrides.items():
            router_config.insert_json5(path, json.dumps(setting))
        router = stack.enter_context(contextlib.closing(zenoh.open(router_config)))
        locators = listen_locators(router)
        # The cells as the "router" example configures them.
        cells = {}
        for name, common_name in (("cell1", CELL), ("cell2", OTHER_CELL)):
            user = with_zenoh_example("router").zenoh
            user["connect"]["endpoints"] = locators
            user["transport"]["link"]["tls"] = tls_files(pki, common_name, "connect")
            cells[name] = stack.enter_context(contextlib.closing(open_session(user)))
        publisher = serve_cell(stack, cells["cell1"], "cell1")
        operator = tls_client(stack, pki, OPERATOR, locators)
        viewer = tls_client(stack, pki, VIEWER, locators)
        assert eventually(lambda: "status" in answered(viewer, "cell1"))
        assert answered(operator, "cell1") == set(SERVICES)
        assert answered(viewer, "cell1") == {"status"}
        assert alive_cells(viewer) == ["ftbridge/cell1/alive"]
        key = "ftbridge/cell1/wrench/compensated"
        assert receives(stack, viewer, key, publisher.put, b"wrench")
        # Neither a viewer nor another cell can publish as cell1; cell2 publishes as itself.
        cell2 = cells["cell2"]
        assert not receives(stack, operator, key, partial(viewer.put, key), b"forged by a viewer")
        assert not receives(stack, operator, key, partial(cell2.put, key), b"forged by cell2")
        own_key = "ftbridge/cell2/wrench/compensated"
        assert receives(stack, operator, own_key, partial(cell2.put, own_key), b"own")


# --- MemoryDenyWriteExecute ------------------------------------------------------------

_UNDER_MDWE = r"""
import ctypes, importlib, io, pkgutil, sys, time
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0):
    sys.exit(77)
import mmap
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
except OSError:
    pass
else:
    sys.exit("a writable and executable mapping was allowed: MDWE is not in force")
import ftbridge
for module in pkgutil.walk_packages(ftbridge.__path__, "ftbridge."):
    if not module.name.endswith(".__main__"):
        importlib.import_module(module.name)
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from mcap.writer import CompressionType, Writer
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
rng = np.random.default_rng(7)
np.linalg.svd(rng.normal(size=(50, 6)))
least_squares(lambda x: x - 1.0, np.zeros(3))
Rotation.from_rotvec(rng.normal(size=3)).as_quat()
writer = Writer(io.BytesIO(), compression=CompressionType.ZSTD)
writer.start()
writer.finish()
a = open_session({"listen": {"endpoints": ["tcp/127.0.0.1:0"]}})
b = open_session({"listen": {"endpoints": []}, "connect": {"endpoints": listen_locators(a)}})
sub = b.declare_subscriber("ftbridge/x")
deadline = time.monotonic() + 5
while sub.try_recv() is None:
    assert time.monotonic() < deadline, "no sample over zenoh"
    a.put("ftbridge/x", b"1")
    time.sleep(0.02)
sub.undeclare(); b.close(); a.close()
print("ok")
"""


def test_the_daemon_runs_without_writable_executable_memory() -> None:
    # MemoryDenyWriteExecute=yes in the units; the kernel's PR_SET_MDWE (Linux >= 6.3) is
    # the same rule for one process and its children.
    result = subprocess.run(
        [sys.executable, "-c", _UNDER_MDWE], capture_output=True, text=True, timeout=60, check=False
    )
    if result.returncode == 77:
        pytest.skip("the kernel has no PR_SET_MDWE (Linux < 6.3)")
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip() == "ok"
