"""The contract between udwer roles: messages, their encoding, key expressions and the run config.

Nothing here imports torch, and only ``envs`` gymnasium; every role imports this package and no other role's
(``tests/test_layers.py`` checks it). What only one role needs lives in that role's package.
"""

from protocol.codec import PROTOCOL_VERSION, ProtocolError, decode, encode

__all__ = ["PROTOCOL_VERSION", "ProtocolError", "decode", "encode"]
