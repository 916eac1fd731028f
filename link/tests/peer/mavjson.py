"""JSON for the MAVLink peers: every float as its float32 bit pattern, so that the Rust side
compares what it sent exactly."""
import struct


def bits(v):
    return struct.unpack('<I', struct.pack('<f', v))[0]


def plain(v):
    if isinstance(v, float):
        return {'f32': bits(v)}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    return v
