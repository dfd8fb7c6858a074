"""The Net F/T driver against a device side written from ATI's manual alone
(:mod:`netft_manual_box`), so that the driver is never checked only against the emulator.

The pages are laid out as a live box serves them (every element, integer ranges, "Nm",
"Enabled", hex status strings), with values of this test's own.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from netft_manual_box import LOOPBACK, ManualBox

from ftbridge.drivers.base import DriverError, DriverOptions, Stamped
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver, NetFtReading

FAST = DriverOptions(silence_timeout_s=0.5, backoff_initial_s=0.02, backoff_max_s=0.2)
# Gauge saturation (bit 17) and a tripped monitor condition (bit 16), each with bit 31, the
# error summary (manual 9620-05-NET FT, table 17.1).
SATURATED = 0x80020000
MONITOR_TRIPPED = 0x80010000


def settings_page(
    *, config: int = 3, calibration: int = 1, rdt: str = "Enabled", rate: int = 1000
) -> bytes:
    """``netftapi2.xml`` of a box whose active configuration is ``config``."""
    return f"""<?xml version="1.0"?>
<netft>
<runstat>0x00000000</runstat><runrate>7000</runrate>
<runpkmx>0;0;0;0;0;0</runpkmx><runpkmn>0;0;0;0;0;0</runpkmn>
<runmcb>0x00000000</runmcb><runmco>0x00</runmco><runmcl>0</runmcl>
<cfgnam>bench</cfgnam><cfgcalsel>{calibration}</cfgcalsel><cfgcalsn>FT99001</cfgcalsn>
<scfgfu>lbf</scfgfu><scfgtu>lbf-in</scfgtu>
<cfgtfx>0;0;0;0;0;0</cfgtfx><scfgtdu>mm</scfgtdu><scfgtau>degrees</scfgtau>
<cfgcpf>2000</cfgcpf><cfgcpt>500</cfgcpt>
<cfgmr>75;75;150;150;150;150</cfgmr><cfgusra>empty</cfgusra><cfgusrb>empty</cfgusrb>
<setcfgsel>{config}</setcfgsel><setpke>0</setpke><setmce>0</setmce>
<setbias>0;0;0;0;0;0</setbias>
<setuserfilter>0</setuserfilter>
<nethwaddr>00:16:BD:00:00:01</nethwaddr><netip>192.168.1.1</netip>
<comnetip>192.168.1.1</comnetip><comnetdhcp>Disabled</comnetdhcp>
<comrdte>{rdt}</comrdte><comrdtrate>{rate}</comrdtrate><comrdtbsiz>4</comrdtbsiz>
<prodname>Net F/T</prodname><mfgdigsn>LOT0001</mfgdigsn><mfgdigver>2.2.59</mfgdigver>
</netft>
""".encode()


CALIBRATION_PAGE = b"""<?xml version="1.0"?>
<netftCalibration>
<calsn>FT99001</calsn><calpn>SI-330-30</calpn><calfu>lbf</calfu><caltu>lbf-in</caltu>
<calcpf>2000</calcpf><calcpt>500</calcpt><scalfu>lbf</scalfu><scaltu>lbf-in</scaltu>
<calmr>75;75;150;150;150;150</calmr>
</netftCalibration>
"""


def pages(**settings: object) -> dict[str, bytes]:
    page = settings_page(**settings)  # type: ignore[arg-type]
    return {
        "/netftapi2.xml": page,
        "/netftapi2.xml?index=3": page,
        "/netftcalapi.xml": CALIBRATION_PAGE,
        "/netftcalapi.xml?index=1": CALIBRATION_PAGE,
    }


COUNTS = (2000, -4000, 6000, 500, -1000, 1500)
SCRIPT: list[tuple[int, tuple[int, int, int, int, int, int]]] = [
    (0, COUNTS),
    (SATURATED, COUNTS),
    (MONITOR_TRIPPED, COUNTS),
    (0, COUNTS),
]


def receive(driver: NetFtDriver, count: int, timeout_s: float = 5.0) -> list[Stamped[NetFtReading]]:
    samples: list[Stamped[NetFtReading]] = []
    deadline = time.monotonic() + timeout_s
    while len(samples) < count and time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    return samples


def config_for(box: ManualBox, **overrides: object) -> NetFtConfig:
    return NetFtConfig(
        host=LOOPBACK,
        rdt_port=box.rdt_port,
        http_port=box.http_port,
        tcp_port=box.tcp_port,
        options=FAST,
        **overrides,  # type: ignore[arg-type]
    )


@pytest.fixture
def box() -> Iterator[ManualBox]:
    with ManualBox(pages(), SCRIPT) as manual_box:
        yield manual_box


def test_the_driver_reads_a_live_box_page_and_the_calibration_its_configuration_uses(
    box: ManualBox,
) -> None:
    with NetFtDriver(config_for(box)) as driver:
        settings = driver.settings
        assert settings is not None
        assert (settings.active_configuration, settings.calibration_index) == (3, 1)
        assert (settings.configuration_name, settings.product_name) == ("bench", "Net F/T")
        assert settings.rdt_enabled is True
        assert settings.max_ranges == (75.0, 75.0, 150.0, 150.0, 150.0, 150.0)
        assert driver.calibration is not None
        assert driver.calibration.serial == "FT99001"
        assert box.pages_requested == ["/netftapi2.xml", "/netftcalapi.xml?index=1"]


def test_status_bits_are_read_as_the_manual_assigns_them(box: ManualBox) -> None:
    with NetFtDriver(config_for(box)) as driver:
        samples = receive(driver, len(SCRIPT))
    assert [s.payload.record.status for s in samples] == [status for status, _ in SCRIPT]
    healthy, saturated, tripped, again = (s.payload for s in samples)
    assert saturated.saturated
    assert not saturated.healthy
    assert not tripped.saturated
    assert not tripped.healthy
    assert not healthy.saturated
    assert healthy.healthy
    assert again.healthy
    assert tripped.monitor_condition
    assert not saturated.monitor_condition
    assert not healthy.monitor_condition


def test_counts_are_scaled_with_the_box_units(box: ManualBox) -> None:
    lbf_n = 0.45359237 * 9.80665
    with NetFtDriver(config_for(box)) as driver:
        (sample,) = receive(driver, 1)
    # F = counts / cpf lbf, T = counts / cpt lbf-in
    expected = np.array(
        [1.0 * lbf_n, -2.0 * lbf_n, 3.0 * lbf_n] + [t * lbf_n * 0.0254 for t in (1.0, -2.0, 3.0)]
    )
    assert np.allclose(sample.payload.wrench, expected, rtol=1e-12)


def test_buffered_datagrams_are_split_into_records() -> None:
    with ManualBox(pages(), SCRIPT * 3, buffer_size=4) as box:
        with NetFtDriver(config_for(box, mode="buffered")) as driver:
            samples = receive(driver, 12)
        assert [s.payload.record.rdt_sequence for s in samples] == list(range(1, 13))
        assert driver.health().gaps == 0
        assert box.requests[0] == (0x1234, 0x0003, 0)


def test_the_driver_sends_start_bias_and_stop_as_the_manual_lays_them_out(
    box: ManualBox,
) -> None:
    with NetFtDriver(config_for(box)) as driver:
        receive(driver, 1)
        driver.bias()
        driver.reset_threshold_latch()
        deadline = time.monotonic() + 2.0
        while len(box.requests) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    deadline = time.monotonic() + 2.0
    while len(box.requests) < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert box.requests[:4] == [
        (0x1234, 0x0002, 0),
        (0x1234, 0x0042, 0),
        (0x1234, 0x0041, 0),
        (0x1234, 0x0000, 0),
    ]


def test_a_box_with_rdt_disabled_is_refused_with_a_clear_error() -> None:
    with ManualBox(pages(rdt="Disabled"), SCRIPT) as box:
        driver = NetFtDriver(config_for(box))
        with pytest.raises(DriverError, match="comrdte"):
            driver.start()
        driver.close()
        assert box.requests == []


def test_readcalinfo_from_the_manual_layout() -> None:
    with ManualBox(pages(), SCRIPT, calinfo=(1, 1, 2000, 500)) as box:
        config = config_for(box, calibration_source="tcp", ft_sequence_stride=7)
        with NetFtDriver(config) as driver:
            (sample,) = receive(driver, 1)
            assert driver.scaling.counts_per_force == 2000
    assert sample.payload.record.counts == COUNTS


@pytest.mark.parametrize(("rate", "stride"), [(24, 291), (6, 1166), (1000, 7)])
def test_losses_are_counted_at_a_rate_that_does_not_divide_the_internal_rate(
    rate: int, stride: int
) -> None:
    # The box sends every floor(7000 / comrdtrate)-th internal sample: at 24 Hz every 291st
    # (7000 / 24 = 291.7). Between the second and third record 200 are lost.
    lost = 200
    steps = [0, 1, 2 + lost, 3 + lost]
    box = ManualBox(
        pages(rate=rate), SCRIPT, stride=stride, ft_sequences=[1000 + n * stride for n in steps]
    )
    with box, NetFtDriver(config_for(box)) as driver:
        samples = receive(driver, len(SCRIPT))
        health = driver.health()
    assert [s.payload.record.rdt_sequence for s in samples] == [1, 2, 3, 4]
    assert (health.gaps, health.reordered, health.resyncs) == (lost, 0, 0)
