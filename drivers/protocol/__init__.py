"""Framed binary serial protocols (base controller, tying tool) and the RGB-D wire codec.

Everything here is pure (bytes in, typed values or typed errors out) except `link`, which
runs a protocol over a pyserial port. The byte layouts are documented in docs/protocols.md.
"""
