"""Third-party Net F/T clients, unchanged, against the emulator on 127.0.0.1.

- ``NetFT`` (pip package by CameronDevine, module ``NetFT``): RDT streaming, single
  measurements, its own tare, the device bias and stop. The library connects its socket to
  port 49152 when it is constructed and has no way to choose another, so these tests bind
  the emulator's RDT socket to 127.0.0.1:49152 (its HTTP and TCP servers to port 0) and
  are skipped, with the reason, when that port is taken.
- ATI's own sample clients (the Java NetFTSampleGUI and its kin) read the configuration
  before they stream: ``netftapi2.xml?index=0`` for ``setcfgsel``, then
  ``netftapi2.xml?index=<setcfgsel>`` for ``cfgcalsel``, ``cfgnam``, ``cfgcpf``, ``cfgcpt``,
  ``comrdtrate``, ``scfgfu``, ``scfgtu`` and ``cfgmr``, then
  ``netftcalapi.xml?index=<cfgcalsel>`` for ``calsn``. That sequence is run here with
  urllib, reading each value between its tags as those clients do.
"""

from __future__ import annotations

import re
import socket
import struct
import time
import urllib.error
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest
from NetFT import Sensor  # type: ignore[import-untyped]  # the package ships no types
from numpy.typing import NDArray

from ftbridge.drivers.netft_codec import RDT_PORT
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"
WRENCH = np.array([12.5, -3.25, 80.0, 0.5, -0.75, 1.25])  # N, N*m
COUNTS_PER_UNIT = 1_000_000  # the emulator's default cpf and cpt


class ConstantSource:
    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return WRENCH, False


@pytest.fixture
def emulator() -> Iterator[NetFtEmulator]:
    with NetFtEmulator(ConstantSource(), NetFtEmulatorConfig(host=LOOPBACK)) as box:
        yield box


@pytest.fixture
def fixed_port_emulator() -> Iterator[NetFtEmulator]:
    """The emulator with its RDT socket on 127.0.0.1:49152, where NetFT sends."""
    box = NetFtEmulator(ConstantSource(), NetFtEmulatorConfig(host=LOOPBACK, rdt_port=RDT_PORT))
    try:
        box.start()
    except OSError as err:
        box.close()
        pytest.skip(f"127.0.0.1:{RDT_PORT}, the port NetFT hard-codes, is taken: {err}")
    try:
        yield box
    finally:
        box.close()


@pytest.fixture
def sensor(fixed_port_emulator: NetFtEmulator) -> Iterator[Sensor]:
    client = Sensor(LOOPBACK)
    client.sock.settimeout(5.0)  # a lost datagram fails the test instead of hanging it
    yield client
    client.sock.close()


def get(emulator: NetFtEmulator, path: str) -> str:
    host, port = emulator.http_address
    with urllib.request.urlopen(f"http://{host}:{port}/{path}", timeout=5.0) as page:
        return str(page.read().decode())


def between(text: str, tag: str) -> str:
    match = re.search(f"<{tag}>(.*?)</{tag}>", text, re.DOTALL)
    assert match is not None, f"<{tag}> is missing"
    return match.group(1)


def wait_until(condition: object, timeout_s: float = 3.0) -> bool:
    assert callable(condition)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return bool(condition())


# --- NetFT (CameronDevine) -------------------------------------------------------------------


def test_netft_streams_counts_of_the_measured_wrench(
    fixed_port_emulator: NetFtEmulator, sensor: Sensor
) -> None:
    sensor.startStreaming(handler=False)
    readings = np.array([sensor.receive() for _ in range(50)])
    assert np.array_equal(readings, np.tile(np.rint(WRENCH * COUNTS_PER_UNIT), (50, 1)))
    sensor.stopStreaming()
    assert wait_until(lambda: fixed_port_emulator.client is None)


def test_netft_single_measurements(fixed_port_emulator: NetFtEmulator, sensor: Sensor) -> None:
    force = sensor.getForce()
    torque = sensor.getTorque()
    assert np.allclose(np.array(force + torque) / COUNTS_PER_UNIT, WRENCH, atol=1e-6)
    assert fixed_port_emulator.client is None  # a request for one record ends after it
    assert fixed_port_emulator.stats().records_sent == 2


def test_netft_tare_then_readings_are_relative(
    fixed_port_emulator: NetFtEmulator, sensor: Sensor
) -> None:
    mean = sensor.tare(n=10)
    assert np.allclose(np.array(mean) / COUNTS_PER_UNIT, WRENCH, atol=1e-6)
    assert np.allclose(sensor.getMeasurement(), 0.0)
    sensor.zero()
    assert np.allclose(np.array(sensor.getMeasurement()) / COUNTS_PER_UNIT, WRENCH, atol=1e-6)


def test_netft_device_bias_command(fixed_port_emulator: NetFtEmulator, sensor: Sensor) -> None:
    sensor.send(0x0042)  # RDT set software bias, through the client's own request packer
    assert wait_until(lambda: any(fixed_port_emulator.bias_counts))
    assert sensor.getMeasurement() == [0, 0, 0, 0, 0, 0]


def test_netft_streaming_thread_and_stop(
    fixed_port_emulator: NetFtEmulator, sensor: Sensor
) -> None:
    sensor.startStreaming()  # the client's receive thread keeps the latest reading
    assert wait_until(lambda: getattr(sensor, "data", None) is not None)
    assert np.allclose(np.array(sensor.force()) / COUNTS_PER_UNIT, WRENCH[:3], atol=1e-6)
    assert np.allclose(np.array(sensor.torque()) / COUNTS_PER_UNIT, WRENCH[3:], atol=1e-6)
    sensor.stopStreaming()
    assert wait_until(lambda: fixed_port_emulator.client is None)
    # The thread waits in recv() for one more datagram before it sees the stop: send it one.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as wake:
        wake.sendto(
            struct.pack(">IIIiiiiii", 0, 0, 0, 0, 0, 0, 0, 0, 0),
            (LOOPBACK, sensor.sock.getsockname()[1]),
        )
    sensor.thread.join(timeout=5.0)
    assert not sensor.thread.is_alive()


# --- ATI's configuration read --------------------------------------------------------------


def test_ati_client_configuration_read(emulator: NetFtEmulator) -> None:
    first = get(emulator, "netftapi2.xml?index=0")
    active = int(between(first, "setcfgsel"))
    page = get(emulator, f"netftapi2.xml?index={active}")
    calibration = int(between(page, "cfgcalsel"))
    cal_page = get(emulator, f"netftcalapi.xml?index={calibration}")
    c = emulator.config
    assert (active, calibration) == (0, 0)
    assert between(page, "cfgnam") == c.configuration_name
    assert float(between(page, "cfgcpf")) == c.scaling.counts_per_force
    assert float(between(page, "cfgcpt")) == c.scaling.counts_per_torque
    assert int(between(page, "comrdtrate")) == c.rdt_rate_hz
    assert (between(page, "scfgfu"), between(page, "scfgtu")) == ("N", "Nm")
    assert [float(r) for r in between(page, "cfgmr").split(";")] == list(c.max_ranges)
    assert between(cal_page, "calsn") == c.serial
    assert between(page, "prodname") == c.product_name


def test_ati_client_reads_a_configuration_selected_through_the_cgis(
    emulator: NetFtEmulator,
) -> None:
    get(emulator, "config.cgi?cfgid=4&cfgnam=lbf%20tool&cfgcalsel=0&cfgfu=1&cfgtu=1")
    get(emulator, "setting.cgi?setcfgsel=4")
    first = get(emulator, "netftapi2.xml?index=0")
    active = int(between(first, "setcfgsel"))
    page = get(emulator, f"netftapi2.xml?index={active}")
    assert active == 4
    assert between(page, "cfgnam") == "lbf tool"
    assert (between(page, "scfgfu"), between(page, "scfgtu")) == ("lbf", "lbf-in")
    # Calibrated ranges in the configuration's units: 1000 N is 224.81 lbf.
    assert float(between(page, "cfgmr").split(";")[0]) == pytest.approx(1000 / 4.4482216152605)
    # Configuration 0 is unchanged, and reading it does not select it.
    assert between(first, "scfgfu") == "N"
    assert int(between(get(emulator, "netftapi2.xml?index=4"), "setcfgsel")) == 4


def test_an_unknown_page_is_not_found(emulator: NetFtEmulator) -> None:
    with pytest.raises(urllib.error.HTTPError) as error:
        get(emulator, "nosuch.htm")
    assert error.value.code == 404
    error.value.close()
