"""The attachment rmw_zenoh expects on every sample (its design document, "Publishers").

33 bytes, little-endian: the publisher's sequence number (int64, from 1), the source
timestamp (int64 ns since the UNIX epoch, when the sample was put), the GID's length (one
byte, 16) and the publisher's GID (16 bytes). This is the layout of rmw_zenoh 0.2.4 and later
(Jazzy) and 0.6 and later (Kilted, Rolling); earlier releases wrote named key-value pairs
and read only those. A subscriber drops a sample without an attachment. A service
request carries the same layout with the client's GID, and its reply echoes the request's
sequence number and client GID with the reply's own timestamp.
"""

from __future__ import annotations

import struct

GID_SIZE = 16
_LAYOUT = struct.Struct(f"<qqB{GID_SIZE}s")


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment of one sample.

    Raises
    ------
    ValueError
        When ``gid`` is not 16 bytes or a number does not fit an int64.
    """
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    try:
        return _LAYOUT.pack(sequence_number, source_timestamp_ns, GID_SIZE, gid)
    except struct.error as err:
        raise ValueError(f"attachment: {err}") from err


def decode_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """``(sequence_number, source_timestamp_ns, gid)`` of an attachment.

    Raises
    ------
    ValueError
        When ``raw`` is not 33 bytes with a GID length of 16.
    """
    if len(raw) != _LAYOUT.size:
        raise ValueError(f"an attachment is {_LAYOUT.size} bytes, got {len(raw)}")
    sequence_number, stamp_ns, length, gid = _LAYOUT.unpack(raw)
    if length != GID_SIZE:
        raise ValueError(f"an attachment's GID is {GID_SIZE} bytes, got a length of {length}")
    return sequence_number, stamp_ns, gid
