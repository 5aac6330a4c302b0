"""The one exception every qhil codec raises, and the fixed set of reasons.

A decoder in :mod:`protocols` never raises anything but :class:`ProtocolError`
on malformed input; an encoder raises it when asked to put a value on the
wire that the format cannot carry.  ``reason`` is one member of
:class:`Reason`, so a service can count rejections by reason without parsing
messages.  ``ProtocolError`` derives from :class:`ValueError`, so callers
that already catch ``ValueError`` keep working.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["Reason", "ProtocolError"]


class Reason(str, Enum):
    """Why a frame, sample or message was refused (the value is the log/counter key)."""

    LENGTH = "length"              #: wrong number of bytes / DLC
    CRC = "crc"                    #: integrity check failed
    MAGIC = "magic"                #: wrong magic bytes
    VERSION = "version"            #: unsupported layout version
    SCHEMA = "schema"              #: unknown schema name, type code or message type
    RANGE = "range"                #: value outside what the field can carry
    VALUE = "value"                #: NaN/inf where not allowed, t1 <= t0, bad enum, ...
    KEY = "key"                    #: invalid vehicle id / service name for a key expression
    INCOMPLETE = "incomplete"      #: a multi-frame sample stopped before its last frame
    DUPLICATE = "duplicate"        #: a frame of a sample arrived twice
    OUT_OF_ORDER = "out_of_order"  #: a frame arrived after a later frame of the same sample
    MIXED = "mixed"                #: frames of different samples met within one sample


class ProtocolError(ValueError):
    """Malformed or unrepresentable wire data.

    Attributes:
        reason: the :class:`Reason` member.
        detail: one human-readable line saying what was wrong.
    """

    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail
