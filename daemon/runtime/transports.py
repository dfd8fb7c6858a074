"""The drivers a configuration names: the F/T transports by name, and the pose streams.

The F/T transports form a registry in the manner of python-can's interfaces: each
``[sensor] transport`` name maps to the function that builds its driver from the
configuration's sections, and the driver's module is imported only when that transport is
chosen (CANopen's stack is not loaded for a Net F/T). A new transport is one entry here and
its name in :class:`~ftbridge.daemon.config.SensorConfig`; the pipeline reads every F/T
driver through :class:`~ftbridge.drivers.base.FtReading` and needs no change.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from ftbridge.daemon.config import Config

if TYPE_CHECKING:
    from ftbridge.drivers.base import DriverBase
    from ftbridge.drivers.egm import EgmDriver
    from ftbridge.drivers.emscon import EmsconDriver

#: Builds a transport's driver (not started) from the configuration.
FtDriverFactory = Callable[[Config], "DriverBase[Any, Any]"]


def _can_kwargs(config: Config) -> dict[str, Any]:
    c = config.can
    return {"host": c.host, "port": c.port} if c.host else {}


def _netft(config: Config) -> DriverBase[Any, Any]:
    from ftbridge.drivers.netft import NetFtConfig, NetFtDriver

    n = config.netft
    return NetFtDriver(
        NetFtConfig(
            n.host,
            rdt_port=n.rdt_port,
            http_port=n.http_port,
            tcp_port=n.tcp_port,
            mode=n.mode,
            calibration_source=n.calibration_source,
            receive_buffer_bytes=n.receive_buffer_bytes,
            ft_sequence_stride=n.ft_sequence_stride,
        )
    )


def _netft_can(config: Config) -> DriverBase[Any, Any]:
    from ftbridge.drivers.netft_can import CanBusConfig, NetFtCanConfig, NetFtCanDriver

    c = config.can
    return NetFtCanDriver(
        NetFtCanConfig(
            base_id=c.base_id,
            counts_per_force=c.counts_per_force,
            counts_per_torque=c.counts_per_torque,
            bus=CanBusConfig(c.interface, c.channel, _can_kwargs(config)),
            poll_rate_hz=c.poll_rate_hz,
        )
    )


def _canopen(config: Config) -> DriverBase[Any, Any]:
    from ftbridge.drivers.canopen_ft import CanOpenFtConfig, CanOpenFtDriver

    # The driver opens the bus itself, echoing its own frames as SYNC-bounded assembly needs,
    # and reopens it after a bus failure.
    c = config.can
    return CanOpenFtDriver(
        CanOpenFtConfig(
            node_id=c.node_id,
            interface=c.interface,
            channel=c.channel,
            bus_kwargs=_can_kwargs(config),
            sync_period_s=c.sync_period_s,
        )
    )


#: ``[sensor] transport`` -> its driver's factory.
FT_TRANSPORTS: dict[str, FtDriverFactory] = {
    "netft": _netft,
    "netft_can": _netft_can,
    "canopen": _canopen,
}


def build_ft_driver(config: Config) -> DriverBase[Any, Any]:
    """The F/T driver of ``[sensor] transport`` (not started)."""
    return FT_TRANSPORTS[config.sensor.transport](config)


def build_pose_drivers(
    config: Config,
) -> tuple[EmsconDriver | None, EgmDriver | None]:
    """The tracker and robot drivers that ``[tracker]`` and ``[robot]`` enable."""
    from ftbridge.drivers.egm import EgmConfig, EgmDriver
    from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver

    t, r = config.tracker, config.robot
    tracker = (
        EmsconDriver(EmsconConfig(t.host, port=t.port, time_separation_ms=t.time_separation_ms))
        if t.enabled
        else None
    )
    robot = (
        EgmDriver(
            EgmConfig(
                host=r.host,
                port=r.port,
                controller_host=r.controller_host,
                measured_force_layout=r.measured_force_layout,
                receive_buffer_bytes=r.receive_buffer_bytes,
            )
        )
        if r.enabled
        else None
    )
    return tracker, robot
