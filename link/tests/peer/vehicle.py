"""pymavlink plays the autopilot of a recorded flight, for tests/it/mavlink.rs.

Binds a UDP port on 127.0.0.1 and prints it. From the first datagram that `pilotage run
--mavlink udpout:127.0.0.1:PORT` sends, it plays the recording's telemetry on the wall clock,
as PX4 or ArduPilot would stream it (system 1, component 1): HEARTBEAT at 1 Hz, ATTITUDE at
50 Hz and ALTITUDE at 10 Hz (telemetry.csv's roll, pitch and height; the yaw from
groundtruth.csv), GPS_RAW_INT at 5 Hz when asked (groundtruth.csv's position, `h_acc` from
`--gps-hacc`, default 1.5 m), and a TIMESYNC
request at 1 Hz; it answers pilotage's TIMESYNC requests. Events change what it sends at a
time after the start: the height raised (`--altitude-step T:METRES`), a roll step (`--roll-step
T:DEGREES`), the heartbeat stopped (`--heartbeat-stop T`), the GNSS moved north
(`--gps-offset T:METRES`), a flood of 10 000 datagrams/s for a while (`--flood T:SECONDS`:
in turn a valid SYS_STATUS, one with a wrong CRC, one of an unknown id, one cut short and 40
random bytes; their counts printed), and an operator's position fix from a ground station
(system 255, component 190) routed through the autopilot (`--position-estimate T:SIGMA`, any
number of them: COMMAND_INT MAV_CMD_EXTERNAL_POSITION_ESTIMATE to component 197 with the truth's
position at T and SIGMA, `nan` allowed, as its accuracy). After `--duration` seconds, or 2 s without a frame from pilotage, it
prints one JSON object per message received (header, signature flag, receive time, fields with
every float as its float32 bits) and the parser's counters.

usage: vehicle.py --profile px4|ardupilot --recording DIR [--duration S] [events]
"""
import argparse
import bisect
import csv
import json
import math
import os
import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavjson import plain

ap = argparse.ArgumentParser()
ap.add_argument('--profile', choices=['px4', 'ardupilot'], required=True)
ap.add_argument('--recording', required=True)
ap.add_argument('--duration', type=float, default=60.0)
ap.add_argument('--gps', action='store_true', help='send GPS_RAW_INT at 5 Hz')
ap.add_argument('--gps-hacc', type=float, default=1.5, help="GPS_RAW_INT's h_acc, m")
ap.add_argument('--altitude-step', default=None)
ap.add_argument('--roll-step', default=None)
ap.add_argument('--heartbeat-stop', type=float, default=None)
ap.add_argument('--gps-offset', default=None)
ap.add_argument('--flood', default=None, help='T:SECONDS of 10 000 datagrams/s of bad input')
ap.add_argument('--position-estimate', action='append', default=[], help='T:SIGMA, from a GCS')
args = ap.parse_args()


def step(spec):
    if spec is None:
        return (math.inf, 0.0)
    t, v = spec.split(':')
    return (float(t), float(v))


alt_step, roll_step, gps_offset = step(args.altitude_step), step(args.roll_step), step(args.gps_offset)
flood = step(args.flood)
hb_stop = math.inf if args.heartbeat_stop is None else args.heartbeat_stop
estimates = sorted(step(e) for e in args.position_estimate)


def table(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows


tel = table(f'{args.recording}/telemetry.csv')
truth = table(f'{args.recording}/groundtruth.csv')
tel_t = [float(r['t']) for r in tel]
truth_t = [float(r['t']) for r in truth]
t0 = tel_t[0]


def at(rows, ts, t, key):
    i = min(max(bisect.bisect_left(ts, t), 1), len(ts) - 1)
    a, b = rows[i - 1], rows[i]
    if not a.get(key) or not b.get(key):
        return float(a.get(key) or b.get(key))
    w = min(max((t - ts[i - 1]) / max(ts[i] - ts[i - 1], 1e-9), 0.0), 1.0)
    return float(a[key]) * (1 - w) + float(b[key]) * w


sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(('127.0.0.1', 0))
print(sock.getsockname()[1], flush=True)


class Out:
    def __init__(self):
        self.peer = None

    def write(self, buf):
        if self.peer is not None:
            sock.sendto(buf, self.peer)


out = Out()
mav = mavlink2.MAVLink(out, srcSystem=1, srcComponent=1)
mav.robust_parsing = True
gcs = mavlink2.MAVLink(out, srcSystem=255, srcComponent=190)
autopilot = mavlink2.MAV_AUTOPILOT_PX4 if args.profile == 'px4' else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA

received = []
flood_sent = {'valid': 0, 'bad_crc': 0, 'unknown_id': 0, 'truncated': 0, 'random': 0}


def flood_batch(n):
    # One datagram each: what an autopilot's link could carry when it goes wrong.
    out = []
    for i in range(n):
        kind = ('valid', 'bad_crc', 'unknown_id', 'truncated', 'random')[i % 5]
        m = mavlink2.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, -1, 0, 0, 0, 0, 0, 0)
        buf = bytearray(m.pack(mav))
        if kind == 'bad_crc':
            buf[-1] ^= 0x5A
        elif kind == 'unknown_id':
            buf[7:10] = (11030).to_bytes(3, 'little')
        elif kind == 'truncated':
            buf = buf[:-5]
        elif kind == 'random':
            buf = bytearray(os.urandom(40))
        flood_sent[kind] += 1
        out.append(bytes(buf))
    return out

sock.settimeout(args.duration + 30)
data, peer = sock.recvfrom(65536)
out.peer = peer
start = time.monotonic()
boot = start - 10.0  # the autopilot booted 10 s before
pending = [data]
next_att = next_alt = next_hb = next_ts = next_gps = 0.0
last_rx = start
sock.setblocking(False)
while True:
    now = time.monotonic()
    el = now - start
    if el > args.duration or now - last_rx > 2.0:
        break
    while True:
        try:
            d, _ = sock.recvfrom(65536)
            pending.append(d)
        except BlockingIOError:
            break
    for d in pending:
        last_rx = time.monotonic()
        for m in mav.parse_buffer(d) or []:
            if m.get_type() == 'BAD_DATA':
                continue
            if m.get_type() == 'TIMESYNC' and m.tc1 == 0:
                mav.timesync_send(int((time.monotonic() - boot) * 1e9), m.ts1)
            received.append({
                'type': m.get_type(), 'id': m.get_msgId(), 'seq': m.get_seq(), 'sys': m.get_srcSystem(),
                'comp': m.get_srcComponent(), 'signed': bool(getattr(m, '_signed', False)),
                'mavlink2': m.get_msgbuf()[0] == 0xFD, 'rx_s': time.monotonic() - start,
                'fields': {k: plain(v) for k, v in m.to_dict().items() if k != 'mavpackettype'},
            })
    pending = []
    t = t0 + el
    boot_ms = int((now - boot) * 1000)
    if el >= next_hb and el < hb_stop:
        mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, mavlink2.MAV_STATE_ACTIVE)
        next_hb += 1.0
    if el >= next_att:
        roll = math.radians(at(tel, tel_t, t, 'roll_deg') + (roll_step[1] if el >= roll_step[0] else 0.0))
        pitch = math.radians(at(tel, tel_t, t, 'pitch_deg'))
        yaw = math.radians(at(truth, truth_t, t, 'yaw_deg'))
        mav.attitude_send(boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
        next_att += 0.02
    if el >= next_alt:
        h = at(tel, tel_t, t, 'height_m') + (alt_step[1] if el >= alt_step[0] else 0.0)
        nan = float('nan')
        mav.altitude_send(int((now - boot) * 1e6), h, 1500.0 + h, h, h, nan, nan)
        next_alt += 0.1
    if el >= next_ts:
        mav.timesync_send(0, int((time.monotonic() - boot) * 1e9))
        next_ts += 1.0
    if args.gps and el >= next_gps:
        lat = at(truth, truth_t, t, 'lat_deg') + (gps_offset[1] / 111195.0 if el >= gps_offset[0] else 0.0)
        lon = at(truth, truth_t, t, 'lon_deg')
        mav.gps_raw_int_send(int((now - boot) * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)), 1600000,
                             80, 120, 0, 0, 12, 0, int(round(args.gps_hacc * 1000)), 2500, 0, 0, 0)
        next_gps += 0.2
    while estimates and el >= estimates[0][0]:
        _, sigma = estimates.pop(0)
        lat, lon = at(truth, truth_t, t, 'lat_deg'), at(truth, truth_t, t, 'lon_deg')
        nan = float('nan')
        gcs.command_int_send(1, 197, mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_CMD_EXTERNAL_POSITION_ESTIMATE,
                             0, 0, el, 0.0, sigma, nan, int(round(lat * 1e7)), int(round(lon * 1e7)), nan)
    if flood[0] <= el < flood[0] + flood[1]:
        # 10 000 datagrams a second, in bursts every few ms as the clock allows.
        due = int(10000 * (el - flood[0])) - sum(flood_sent.values())
        for d in flood_batch(min(max(due, 0), 200)):
            sock.sendto(d, out.peer)
    time.sleep(0.002)

for r in received:
    print(json.dumps(r))
print(json.dumps({'type': 'COUNTERS', 'total_packets': mav.total_packets_received,
                  'crc_errors': mav.total_receive_errors, 'flood': flood_sent}), flush=True)
