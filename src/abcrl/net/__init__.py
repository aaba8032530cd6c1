"""Transport: message schemas, the msgpack codec, key expressions, zenoh sessions.

Nothing here computes; nothing in the computational core imports this.
"""
