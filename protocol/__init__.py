"""The wire contract of a PROPS run: key expressions, messages, bytes, validation, and the bus verbs.

The only package that names keys or formats bytes. Specified for other languages in docs/protocol.md.
"""
from .codec import MAX_MESSAGE_BYTES, SCHEMA_VERSION, ProtocolError
from .keys import RunKeys, check_id
from .messages import Ack, Lease, LeaseRequest, Message, Policy, Reject, StopRequest, Submit, Wait, decode

__all__ = [
    "MAX_MESSAGE_BYTES",
    "SCHEMA_VERSION",
    "ProtocolError",
    "RunKeys",
    "check_id",
    "Ack",
    "Lease",
    "LeaseRequest",
    "Message",
    "Policy",
    "Reject",
    "StopRequest",
    "Submit",
    "Wait",
    "decode",
]
