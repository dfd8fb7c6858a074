"""The emulated Net F/T's configuration: pages, ``?index=N``, the CGIs, and what they change
in the RDT stream, READCALINFO and the driver. Wire checks unpack with :mod:`struct` as the
manual lays the record out, not with the project's codec."""

from __future__ import annotations

import re
import socket
import struct
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import ExitStack

import numpy as np
import pytest
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError, DriverOptions, Stamped
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver, NetFtReading, fetch_calinfo
from ftbridge.drivers.netft_codec import ForceUnit, TorqueUnit
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"
FAST = DriverOptions(silence_timeout_s=0.2, backoff_initial_s=0.02, backoff_max_s=0.2)
RECORD = struct.Struct(">IIIiiiiii")
LBF_N = 0.45359237 * 9.80665


class SwitchableSource:
    """A constant wrench the test can change, with a saturation flag."""

    def __init__(self) -> None:
        self.wrench = np.array([10.0, -20.0, 300.0, 1.0, -2.0, 3.0])
        self.saturated = threading.Event()

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.wrench, self.saturated.is_set()


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as resources:
        yield resources


@pytest.fixture
def source() -> SwitchableSource:
    return SwitchableSource()


@pytest.fixture
def emulator(stack: ExitStack, source: SwitchableSource) -> NetFtEmulator:
    return stack.enter_context(NetFtEmulator(source, NetFtEmulatorConfig(host=LOOPBACK)))


def get(emulator: NetFtEmulator, path: str) -> str:
    host, port = emulator.http_address
    with urllib.request.urlopen(f"http://{host}:{port}/{path}", timeout=5.0) as page:
        assert page.status == 200
        return str(page.read().decode())


def tag(text: str, name: str) -> str:
    match = re.search(f"<{name}>(.*?)</{name}>", text)
    assert match is not None, f"<{name}> is missing"
    return match.group(1)


def start_driver(stack: ExitStack, emulator: NetFtEmulator, **overrides: object) -> NetFtDriver:
    config = NetFtConfig(
        host=LOOPBACK,
        rdt_port=emulator.rdt_address[1],
        http_port=emulator.http_address[1],
        tcp_port=emulator.tcp_address[1],
        options=FAST,
        **overrides,  # type: ignore[arg-type]
    )
    return stack.enter_context(NetFtDriver(config))


def receive(driver: NetFtDriver, count: int, timeout_s: float = 5.0) -> list[Stamped[NetFtReading]]:
    samples: list[Stamped[NetFtReading]] = []
    deadline = time.monotonic() + timeout_s
    while len(samples) < count and time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    assert len(samples) == count
    return samples


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def raw_records(emulator: NetFtEmulator, count: int) -> list[tuple[int, ...]]:
    """``count`` records asked for with a bare RDT request, unpacked with struct."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.settimeout(1.0)
        client.sendto(struct.pack(">HHI", 0x1234, 0x0002, count), emulator.rdt_address)
        records: list[tuple[int, ...]] = []
        try:
            while len(records) < count:
                records += list(RECORD.iter_unpack(client.recv(2048)))
        except TimeoutError:
            pass
        return records


# --- pages and ?index= -----------------------------------------------------------------------


def test_index_selects_the_configuration_and_the_calibration(emulator: NetFtEmulator) -> None:
    active = get(emulator, "netftapi2.xml")
    assert get(emulator, "netftapi2.xml?index=0") == active
    assert tag(get(emulator, "netftapi2.xml?index=99"), "cfgnam") == "ftbridge"  # the active
    other = get(emulator, "netftapi2.xml?index=5")
    assert (tag(other, "cfgnam"), tag(other, "setcfgsel")) == ("empty", "0")
    assert tag(get(emulator, "netftcalapi.xml"), "calsn") == emulator.config.serial
    empty = get(emulator, "netftcalapi.xml?index=3")
    assert (tag(empty, "calsn"), tag(empty, "calcpf")) == ("FT0000", "1")


def test_the_settings_page_has_every_element_clients_read(emulator: NetFtEmulator) -> None:
    page = get(emulator, "netftapi2.xml")
    for name in [
        "runstat",
        "runrate",
        "runpkmx",
        "runpkmn",
        "runmcb",
        "runmco",
        "runmcl",
        "cfgnam",
        "cfgcalsel",
        "cfgcalsn",
        "cfgfu",
        "cfgtu",
        "scfgfu",
        "scfgtu",
        "cfgtfx",
        "cfgtdu",
        "cfgtau",
        "scfgtdu",
        "scfgtau",
        "cfgcpf",
        "cfgcpt",
        "cfgmr",
        "cfgusra",
        "cfgusrb",
        "setcfgsel",
        "setuserfilter",
        "setpke",
        "setmce",
        "setbias",
        "mce",
        "mcx",
        "mcc",
        "mcv",
        "mco",
        "nethwaddr",
        "comnetdhcp",
        "comnetip",
        "comnetmsk",
        "comnetgw",
        "comrdte",
        "comrdtrate",
        "comrdtbsiz",
        "comrdtmsyn",
        "comrdtmuid",
        "comeipe",
        "comdnte",
        "prodname",
        "mfgdigsn",
        "mfgdigver",
    ]:
        tag(page, name)
    assert tag(page, "runstat") == "0x00000000"
    assert len(tag(page, "mcv").split(";")) == 16


# --- CGIs ------------------------------------------------------------------------------------


def test_a_configuration_in_other_units_selected_through_the_cgis_still_reads_in_si(
    stack: ExitStack, emulator: NetFtEmulator, source: SwitchableSource
) -> None:
    get(emulator, "config.cgi?cfgid=1&cfgnam=imperial&cfgcalsel=0&cfgfu=1&cfgtu=1")
    get(emulator, "setting.cgi?setcfgsel=1")
    driver = start_driver(stack, emulator)
    assert (driver.scaling.force_unit, driver.scaling.torque_unit) == (
        ForceUnit.LBF,
        TorqueUnit.LBF_IN,
    )
    assert driver.settings is not None
    assert driver.settings.configuration_name == "imperial"
    (sample,) = receive(driver, 1)
    # F_lbf = F_N / u_lbf, quantised to 1/cpf lbf; the driver converts back to N
    counts = np.array(sample.payload.record.counts[:3])
    assert np.array_equal(counts, np.rint(source.wrench[:3] / LBF_N * 1_000_000))
    assert np.allclose(sample.payload.wrench, source.wrench, atol=1e-5)
    calinfo = fetch_calinfo(*emulator.tcp_address)
    assert (calinfo.scaling.force_unit, calinfo.scaling.torque_unit) == (1, 1)


def test_rate_and_buffer_size_from_comm_cgi_apply_at_the_next_start(
    stack: ExitStack, emulator: NetFtEmulator
) -> None:
    get(emulator, "comm.cgi?comrdtrate=500&comrdtbsiz=5")
    page = get(emulator, "netftapi2.xml")
    assert (tag(page, "comrdtrate"), tag(page, "comrdtbsiz")) == ("500", "5")
    driver = start_driver(stack, emulator, mode="buffered")
    samples = receive(driver, 20)
    steps = np.diff([s.sequence for s in samples])
    assert np.all(steps == 14)  # 7000 Hz / 500 Hz internal samples per record
    assert emulator.stats().records_sent % 5 == 0  # whole datagrams of 5
    # The box outputs every n-th sample, n = floor(7000 / 150) = 46: 152 Hz.
    get(emulator, "comm.cgi?comrdtrate=150")
    assert tag(get(emulator, "netftapi2.xml"), "comrdtrate") == "152"


def test_rdt_disabled_through_comm_cgi(stack: ExitStack, emulator: NetFtEmulator) -> None:
    get(emulator, "comm.cgi?comrdte=0")
    assert tag(get(emulator, "netftapi2.xml"), "comrdte") == "Disabled"
    assert raw_records(emulator, 1) == []
    assert emulator.stats().ignored_requests == 1
    driver = NetFtDriver(
        NetFtConfig(host=LOOPBACK, http_port=emulator.http_address[1], options=FAST)
    )
    with pytest.raises(DriverError, match="comrdte"):
        driver.start()
    driver.close()
    get(emulator, "comm.cgi?comrdte=1")
    assert len(raw_records(emulator, 1)) == 1


def test_unknown_parameters_and_bad_values_are_ignored_and_counted(
    emulator: NetFtEmulator,
) -> None:
    get(emulator, "setting.cgi?setcfgsel=16&nosuch=1&setuserfilter=5&setpke=yes")
    page = get(emulator, "netftapi2.xml")
    assert (tag(page, "setcfgsel"), tag(page, "setuserfilter"), tag(page, "setpke")) == (
        "0",
        "5",
        "0",
    )
    assert emulator.stats().ignored_cgi_parameters == 3
    get(emulator, "config.cgi?cfgnam=lost")  # no cfgid: no configuration to write
    assert emulator.stats().ignored_cgi_parameters == 4
    assert tag(get(emulator, "netftapi2.xml"), "cfgnam") == "ftbridge"
    assert emulator.stats().cgi_requests == 2


def test_moncon_cgi_and_the_settings_are_echoed(emulator: NetFtEmulator) -> None:
    get(emulator, "moncon.cgi?setmce=1&mce2=1&mcx2=5&mcc2=-1&mcv2=-250&mco2=0x0A")
    get(emulator, "setting.cgi?setbias0=12&setbias5=-7&setpke=1")
    get(emulator, "config.cgi?cfgid=0&cfgtfx2=132.71&cfgtdu=3&cfgusra=tool%20A")
    page = get(emulator, "netftapi2.xml")
    assert tag(page, "setmce") == "1"
    assert tag(page, "mce").split(";")[2] == "1"
    assert tag(page, "mcx").split(";")[2] == "5"
    assert tag(page, "mcc").split(";")[2] == "-1"
    assert tag(page, "mcv").split(";")[2] == "-250"
    assert tag(page, "mco").split(";")[2] == "0x0A"
    assert tag(page, "setbias") == "12;0;0;0;0;-7"
    assert tag(page, "cfgtfx") == "0;0;132.71;0;0;0"
    assert (tag(page, "cfgusra"), tag(page, "setpke")) == ("tool A", "1")


# --- status word -----------------------------------------------------------------------------


def test_a_monitor_condition_trips_bits_16_and_31_until_the_latch_is_reset(
    stack: ExitStack, emulator: NetFtEmulator, source: SwitchableSource
) -> None:
    # Condition 0: Fz (axis 2) above 250 N in counts, output code 1.
    get(emulator, "moncon.cgi?setmce=1&mce0=1&mcx0=2&mcc0=1&mcv0=250000000&mco0=1")
    driver = start_driver(stack, emulator)
    (tripped,) = receive(driver, 1)
    assert tripped.payload.record.status == 0x80010000
    assert tripped.payload.monitor_condition
    assert not tripped.payload.saturated
    page = get(emulator, "netftapi2.xml")
    assert (tag(page, "runmcb"), tag(page, "runmco"), tag(page, "runmcl")) == (
        "0x00000001",
        "0x01",
        "1",
    )
    assert tag(page, "runstat") == "0x80010000"
    source.wrench = np.array([10.0, -20.0, 200.0, 1.0, -2.0, 3.0])
    time.sleep(0.05)
    driver.drain()
    assert all(s.payload.monitor_condition for s in receive(driver, 5))  # still latched
    driver.reset_threshold_latch()
    assert wait_until(lambda: any(s.payload.healthy for s in driver.drain()))
    assert tag(get(emulator, "netftapi2.xml"), "runmcl") == "0"


def test_saturation_sets_bits_17_and_31_on_the_wire(
    emulator: NetFtEmulator, source: SwitchableSource
) -> None:
    assert raw_records(emulator, 1)[0][2] == 0
    source.saturated.set()
    assert raw_records(emulator, 1)[0][2] == 0x80020000
    assert tag(get(emulator, "netftapi2.xml"), "runstat") == "0x80020000"


def test_peaks_are_logged_in_counts_while_peak_logging_is_on(
    emulator: NetFtEmulator, source: SwitchableSource
) -> None:
    raw_records(emulator, 1)
    assert tag(get(emulator, "netftapi2.xml"), "runpkmx") == "0;0;0;0;0;0"
    get(emulator, "setting.cgi?setpke=1")
    (record,) = raw_records(emulator, 1)
    page = get(emulator, "netftapi2.xml")
    assert tag(page, "runpkmx") == ";".join(str(max(c, 0)) for c in record[3:])
    assert tag(page, "runpkmn") == ";".join(str(min(c, 0)) for c in record[3:])


# --- TCP command interface -------------------------------------------------------------------


def tcp_exchange(emulator: NetFtEmulator, request: bytes, answer_size: int) -> bytes:
    """Send one 20-byte request and read ``answer_size`` bytes (b"" if none within 0.3 s)."""
    with socket.create_connection(emulator.tcp_address, timeout=5.0) as connection:
        connection.sendall(request)
        connection.settimeout(0.3)
        answer = b""
        try:
            while len(answer) < answer_size:
                chunk = connection.recv(answer_size - len(answer))
                if not chunk:
                    break
                answer += chunk
        except TimeoutError:
            pass
        return answer


def calinfo(emulator: NetFtEmulator) -> tuple[int, ...]:
    return struct.unpack(">HBBII6H", tcp_exchange(emulator, b"\x01" + bytes(19), 24))


def read_ft(emulator: NetFtEmulator, sys_commands: int = 0) -> tuple[int, ...]:
    request = struct.pack(">B15xHH", 0x00, 0, sys_commands)
    return struct.unpack(">HH6h", tcp_exchange(emulator, request, 16))


def test_readft_answers_16_bit_counts_that_the_scale_factors_turn_into_the_wrench(
    emulator: NetFtEmulator, source: SwitchableSource
) -> None:
    header, force_unit, torque_unit, cpf, cpt, *factors = calinfo(emulator)
    assert (header, force_unit, torque_unit, cpf, cpt) == (0x1234, 2, 3, 1_000_000, 1_000_000)
    # The smallest factor that fits the calibrated range (1000 N, 2500 N, 120 N*m) in int16;
    # Fz's would be 76296, beyond uint16, and is capped.
    assert factors == [30519, 30519, 65535, 3663, 3663, 3663]
    header, status_high, *counts16 = read_ft(emulator)
    assert (header, status_high) == (0x1234, 0)
    per_unit = np.array([cpf] * 3 + [cpt] * 3)
    # F = counts_16 * s / cpf, within half a 16-bit step
    wrench = np.array(counts16) * np.array(factors) / per_unit
    assert np.all(np.abs(wrench - source.wrench) <= 0.5 * np.array(factors) / per_unit)
    assert emulator.stats().readft_requests == 1


def test_readft_biases_and_reports_the_upper_status_bits(
    emulator: NetFtEmulator, source: SwitchableSource
) -> None:
    assert read_ft(emulator, sys_commands=0x0001)[2:] == (0, 0, 0, 0, 0, 0)  # bit 0: bias
    assert read_ft(emulator)[2:] == (0, 0, 0, 0, 0, 0)
    source.saturated.set()
    assert read_ft(emulator)[1] == 0x8002
    source.saturated.clear()
    assert read_ft(emulator)[1] == 0x8002  # latched
    assert read_ft(emulator, sys_commands=0x0002)[1] == 0  # bit 1: clear the latch


def test_write_commands_are_acknowledged_and_others_ignored(emulator: NetFtEmulator) -> None:
    transform = struct.pack(">BBB6h5x", 0x02, 3, 1, 0, 0, 13271, 0, 0, 0)
    assert tcp_exchange(emulator, transform, 4) == b"\x12\x34\x02\x00"
    threshold = struct.pack(">BBBBbh13x", 0x03, 0, 2, 1, 1, 1000)
    assert tcp_exchange(emulator, threshold, 4) == b"\x12\x34\x03\x00"
    assert tcp_exchange(emulator, b"\x09" + bytes(19), 4) == b""
    assert emulator.stats().ignored_requests == 3
    assert calinfo(emulator)[0] == 0x1234  # the connection's server still answers


def test_an_extended_rdt_request_streams_to_the_address_it_names(emulator: NetFtEmulator) -> None:
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as requester,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener,
    ):
        listener.bind((LOOPBACK, 0))
        listener.settimeout(2.0)
        port = listener.getsockname()[1]
        # >HHIIH: 0x1234, start real-time with the high bit set, 3 records, 127.0.0.1, port
        request = struct.pack(">HHIIH", 0x1234, 0x8002, 3, 0x7F000001, port)
        requester.sendto(request, emulator.rdt_address)
        records = [RECORD.unpack(listener.recv(2048)) for _ in range(3)]
        assert [r[0] for r in records] == [1, 2, 3]
        requester.settimeout(0.2)
        with pytest.raises(TimeoutError):
            requester.recv(2048)  # nothing to the requester itself
    assert emulator.stats().malformed_requests == 0
