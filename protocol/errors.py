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


class RefusalKind(StrEnum):
    """Refusals of messages that decoded cleanly but cannot be believed (``protocol.trust``), by the name nodes
    count them under (``BadInputLog``); the older rules' names are plain strings beside their checks."""

    KEY_NOT_PARSED = "key_not_parsed"
    """A key the protocol cannot parse (``protocol.keys.parse_data_key``): a wildcard (``*``, ``**``, ``$*``) in a
    published key, or a chunk that is no role, id or stream. Its identity cannot be known, so it is never believed."""
    SENDER_MISMATCH = "sender_mismatch"
    """A ``sender`` field that is not the owner of the message's key."""
    WRONG_RUN = "wrong_run"
    """A message of another run."""
    MESSAGE_OUT_OF_RANGE = "message_out_of_range"
    """A peer's message with an entry outside the action bound [-1, 1] (tanh outputs)."""
    OBSERVATION_OUT_OF_RANGE = "observation_out_of_range"
    """An observation whose bounded parts (image features, received messages) leave [-1, 1]."""
    OBSERVATION_NOT_STORABLE = "observation_not_storable"
    """An observation entry that is not finite in the dtype the critic stores it in (a float32 1e30 is inf in a
    float16 column)."""
    METRICS_FOREIGN_NAME = "metrics_foreign_name"
    """A metrics message naming a figure outside its sender's own names (``protocol.trust.metric_names_of``)."""
    ACCESS_DENIED = "access_denied"
    """A message Zenoh's access control dropped on its way in (``--secure``: another role's exact key), as Zenoh's
    own log of this node reports it (``protocol.denials``)."""
