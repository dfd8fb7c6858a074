"""Opening the daemon's zenoh session: safe defaults, the user's ``[zenoh]`` passed through.

Defaults (every config this project ships or tests with): peer mode, multicast scouting
off, one explicit loopback endpoint, ``tcp/127.0.0.1:7447``, a deeper transmission queue
for data and batches sent without waiting to fill. The ``[zenoh]`` table of
the configuration is applied on top, key by key, so a user can make the daemon a client of
a ``zenohd`` router, add TLS or access control, or switch scouting back on -- but nothing
reaches the network unless they say so.

A listen endpoint with port 0 lets the operating system choose the port (as the tests do);
:func:`listen_locators` then reads the bound locators back from zenoh's admin space, which
is enabled read-only for that case only.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from typing import Any

import zenoh

from ftbridge.errors import ConfigError

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"

#: Applied before the user's table; each entry is a zenoh config path and a JSON5 value.
SAFE_DEFAULTS: dict[str, Any] = {
    "mode": "peer",
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": False,
    # Room for 16 batches (zenoh's default is 2) in the data queue a wrench sample goes
    # through: with two, the tx thread losing its core for about a millisecond dropped
    # samples at 7000 Hz (bench/e2e_bench.py).
    "transport/link/tx/queue/size/data": 16,
    # No sample is held back for others to join its batch (zenoh's default holds one up to
    # 1 ms: p99 3.1 ms at 1000 Hz), yet the samples put while the tx thread was busy leave
    # together. The wrench publishers are not "express" (a batch of their own each): at
    # 7000 Hz a burst of them filled the queue, and each put then waited for room.
    "transport/link/tx/queue/batching/time_limit": 0,
}


def _flatten(table: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``{"a": {"b": 1}}`` -> ``("a/b", 1)``: zenoh's config paths from a nested TOML table."""
    for key, value in table.items():
        path = f"{prefix}/{key}" if prefix else key
        if isinstance(value, Mapping):
            yield from _flatten(value, path)
        else:
            yield path, value


def build_config(user: Mapping[str, Any], listen: str | None = None) -> zenoh.Config:
    """A zenoh configuration: :data:`SAFE_DEFAULTS`, the listen endpoint, then ``user``.

    Parameters
    ----------
    user : mapping
        The ``[zenoh]`` table of the daemon's configuration (nested tables allowed; keys
        are zenoh's configuration paths, e.g. ``connect.endpoints``).
    listen : str, optional
        Listen endpoint (default :data:`DEFAULT_LISTEN`), unless ``user`` sets
        ``listen.endpoints`` itself.

    Raises
    ------
    ConfigError
        When zenoh rejects a key or value; the message names the ``zenoh.`` key.
    """
    config = zenoh.Config()
    entries = dict(SAFE_DEFAULTS)
    entries["listen/endpoints"] = [listen or DEFAULT_LISTEN]
    entries.update(_flatten(user))
    endpoints = entries.get("listen/endpoints", [])
    if isinstance(endpoints, list) and any(str(e).endswith(":0") for e in endpoints):
        entries.setdefault("adminspace/enabled", True)
        entries.setdefault("adminspace/permissions/read", True)
        entries.setdefault("adminspace/permissions/write", False)
    for path, value in entries.items():
        try:
            config.insert_json5(path, json.dumps(value))
        except Exception as err:  # zenoh raises its own ZError type for bad keys
            raise ConfigError(f"zenoh.{path.replace('/', '.')}: {err}") from err
    return config


def open_session(user: Mapping[str, Any], listen: str | None = None) -> zenoh.Session:
    """Open a session with :func:`build_config`; OS and network failures become ConfigError."""
    config = build_config(user, listen)
    try:
        return zenoh.open(config)
    except Exception as err:  # e.g. the endpoint's port is taken
        raise ConfigError(f"zenoh: cannot open a session ({err})") from err


def listen_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The locators the session actually listens on (ports chosen by the OS included).

    Empty when the admin space is not readable (it is enabled for port-0 endpoints only).
    """
    zid = str(session.info.zid())
    for key in (f"@/{zid}/peer", f"@/{zid}/router", f"@/{zid}/client"):
        for reply in session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                info = json.loads(reply.ok.payload.to_bytes())
                return [str(locator) for locator in info.get("locators", [])]
    return []
