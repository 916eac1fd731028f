"""pymavlink plays the autopilot's receiver for link/tests/peer_pymavlink.rs.

Binds a UDP port on 127.0.0.1 and prints it, then parses every datagram with pymavlink's
MAVLink 2 parser (CRC and, given a key, the signature checked) until `count` messages came or
the socket was quiet for 3 s. Prints one JSON object per message: header, signed flag and
fields, each float as its float32 bit pattern (so that the sender can compare exactly); the
parser's counters; and then, for each "lat lon" line on standard input, the north and east of
that point from the origin received, along geographiclib's WGS84 geodesic (an independent check
of the axes and signs of the positions sent).

usage: pymavlink_autopilot.py COUNT [KEY_HEX]
"""
import json
import math
import socket
import sys

from geographiclib.geodesic import Geodesic
from pymavlink.dialects.v20 import common as mavlink2

from mavjson import plain


count = int(sys.argv[1])
mav = mavlink2.MAVLink(None)
mav.robust_parsing = True
if len(sys.argv) > 2:
    mav.signing.secret_key = bytes.fromhex(sys.argv[2])
    mav.signing.sign_outgoing = False
    mav.signing.allow_unsigned_callback = lambda _mav, _msgid: False

sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(('127.0.0.1', 0))
sock.settimeout(3.0)
print(sock.getsockname()[1], flush=True)

origin = None
seen = bad = 0
while seen < count:
    try:
        data = sock.recv(65536)
    except socket.timeout:
        break
    for m in mav.parse_buffer(data) or []:
        if m.get_type() == 'BAD_DATA':
            bad += 1
            continue
        seen += 1
        d = {k: plain(v) for k, v in m.to_dict().items() if k != 'mavpackettype'}
        out = {
            'type': m.get_type(),
            'id': m.get_msgId(),
            'seq': m.get_seq(),
            'sys': m.get_srcSystem(),
            'comp': m.get_srcComponent(),
            'signed': bool(getattr(m, '_signed', False)),
            'fields': d,
        }
        if m.get_type() == 'SET_GPS_GLOBAL_ORIGIN':
            origin = (m.latitude * 1e-7, m.longitude * 1e-7)
        print(json.dumps(out), flush=True)

s = mav.signing
print(json.dumps({'type': 'COUNTERS', 'bad_data': bad, 'total_packets': mav.total_packets_received,
                  'crc_errors': mav.total_receive_errors, 'goodsig': s.goodsig_count,
                  'badsig': s.badsig_count, 'unsigned': s.unsigned_count, 'reject': s.reject_count}),
      flush=True)

# The geodesic north/east of each truth point given on stdin as "lat lon" lines, after the
# messages: the sender compares them with the ODOMETRY x/y it sent.
if origin is not None:
    g = Geodesic.WGS84
    for line in sys.stdin:
        lat, lon = map(float, line.split())
        r = g.Inverse(origin[0], origin[1], lat, lon)
        a = math.radians(r['azi1'])
        print(json.dumps({'type': 'GEODESIC', 'north': r['s12'] * math.cos(a), 'east': r['s12'] * math.sin(a)}),
              flush=True)
