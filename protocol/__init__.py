"""The contract between udwer roles: messages, their encoding, key expressions and the run config.

Nothing here imports torch or gymnasium; every role imports this package and no other role's.
"""

from protocol.codec import PROTOCOL_VERSION, ProtocolError, decode, encode

__all__ = ["PROTOCOL_VERSION", "ProtocolError", "decode", "encode"]
