"""The one error type that decoding raises, whatever is wrong with the bytes."""

from __future__ import annotations

from enum import StrEnum


class DecodeErrorKind(StrEnum):
    """Every way an incoming payload can be refused; nodes count drops per kind."""

    OVERSIZE = "oversize"
    """The payload, or an array in it, is larger than the caps allow."""
    TRUNCATED = "truncated"
    """The payload ends before the msgpack value does."""
    MALFORMED = "malformed"
    """Not msgpack, trailing bytes, or not an array at the top (schema 6: a message is a positional msgpack array)."""
    WRONG_VERSION = "wrong_version"
    """A schema version this build does not speak."""
    WRONG_TYPE = "wrong_type"
    """An unknown message type, or not the type expected on this key."""
    MISSING_FIELD = "missing_field"
    """A field the schema requires is absent."""
    UNKNOWN_FIELD = "unknown_field"
    """A field the schema does not define (refused: no silent extensions)."""
    BAD_FIELD = "bad_field"
    """A scalar field of the wrong type or out of its range."""
    BAD_DTYPE = "bad_dtype"
    """An array dtype outside the whitelist of its field."""
    BAD_SHAPE = "bad_shape"
    """An array whose shape is not allowed or does not match its byte count."""
    NON_FINITE = "non_finite"
    """A float (scalar or array element) that is NaN or infinite."""


class DecodeError(ValueError):
    """Raised for any payload that cannot be turned into a valid message.

    ``kind`` says which rule was broken (for counters); ``str(err)`` says where.
    """

    def __init__(self, kind: DecodeErrorKind, detail: str) -> None:
        super().__init__(f"{kind.value}: {detail}")
        self.kind = kind
        self.detail = detail
