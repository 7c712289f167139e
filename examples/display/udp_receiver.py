#!/usr/bin/env python3
"""Reference UDP receiver for the haptics runtime's display frame (layout version 1).

Standard library only. Decodes each datagram (docs/display-protocol.md), applies the device-side
watchdog rule, and prints one line per event:

    listening 127.0.0.1:PORT
    frame seq=… new=1 force_n=x,y,z norm=… contact=… faults=0x… method=… channels=a0,a1,… freq_hz=…
    reject reason=crc32 bytes=204
    zero reason=watchdog silence_ms=3.1       (no new seq for --watchdog-ms)
    zero reason=faults faults=0x…             (WATCHDOG_ZEROED or SHUTTING_DOWN set)
    live seq=…                                (outputs may move again)
    done datagrams=N frames=… rejected=… zeroings=…

The device-side rule: zero the actuators if no NEW sequence (greater than the last one acted on)
arrived for N ms, or if the frame held has WATCHDOG_ZEROED or SHUTTING_DOWN set.

It stops by itself after --count datagrams or --timeout seconds (exit 0 after --count,
exit 2 on timeout), so tests and scripts can run it unattended.
"""

import argparse
import socket
import struct
import sys
import time
import zlib

MAGIC = b"HXFC"
VERSION = 1
FRAME_BYTES = 204
MAX_CHANNELS = 16
FLAG_FREQUENCY_VALID = 1 << 0
FAULT_SHUTTING_DOWN = 1 << 7
FAULT_WATCHDOG_ZEROED = 1 << 16
RESTART_WINDOW = 1024

# Little-endian, no padding; offsets as in docs/display-protocol.md.
FRAME = struct.Struct("<4sHHQQQQ3ffIIIHH16f16fI")
assert FRAME.size == FRAME_BYTES


class FrameError(Exception):
    """A datagram that cannot be used; args[0] names the field."""


def decode(data):
    """Decodes one frame into a dict, with the same checks in the same order as the Rust decoder."""
    if len(data) < 8:
        raise FrameError("short")
    if data[0:4] != MAGIC:
        raise FrameError("magic")
    version, frame_bytes = struct.unpack_from("<HH", data, 4)
    if version != VERSION:
        raise FrameError("version")
    if frame_bytes != FRAME_BYTES:
        raise FrameError("frame_bytes")
    if len(data) < FRAME_BYTES:
        raise FrameError("short")
    if len(data) > FRAME_BYTES:
        raise FrameError("long")
    v = FRAME.unpack(data)
    # zlib.crc32 is CRC-32/IEEE, the same as the frame's.
    if v[-1] != zlib.crc32(data[:FRAME_BYTES - 4]) & 0xFFFFFFFF:
        raise FrameError("crc32")
    frame = {
        "seq": v[3],
        "deadline_ns": v[4],
        "published_ns": v[5],
        "sent_ns": v[6],
        "force_n": v[7:10],
        "force_norm_n": v[10],
        "contact": v[11],
        "faults": v[12],
        "method": v[13],
        "channel_count": v[14],
        "flags": v[15],
    }
    count = frame["channel_count"]
    if count > MAX_CHANNELS:
        raise FrameError("channel_count")
    if frame["contact"] > 2:
        raise FrameError("contact")
    finite = lambda x: x == x and abs(x) != float("inf")  # noqa: E731 (NaN != NaN)
    if not all(finite(f) for f in frame["force_n"]):
        raise FrameError("force_n")
    if not finite(frame["force_norm_n"]):
        raise FrameError("force_norm_n")
    frame["amplitude"] = v[16:16 + count]
    frame["frequency_hz"] = v[32:32 + count]
    for a in frame["amplitude"]:
        if not 0.0 <= a <= 1.0:
            raise FrameError("amplitude")
    for f in frame["frequency_hz"]:
        if not (finite(f) and f >= 0.0):
            raise FrameError("frequency_hz")
    return frame


class Watchdog:
    """The device-side rule, on the receiver's own monotonic clock."""

    def __init__(self, timeout_s):
        self.timeout_s = timeout_s
        self.last_seq = None
        self.last_new_s = None
        self.zero_bits = False
        self.faults = 0

    def arrival(self, frame, now_s):
        """True if the frame is new (act on it); duplicates and late frames do not feed the watchdog."""
        seq = frame["seq"]
        last = self.last_seq
        if last is not None and not (seq > last or last - seq > RESTART_WINDOW):
            return False
        self.last_seq = seq
        self.last_new_s = now_s
        self.faults = frame["faults"]
        self.zero_bits = bool(self.faults & (FAULT_WATCHDOG_ZEROED | FAULT_SHUTTING_DOWN))
        return True

    def silent(self, now_s):
        return self.last_new_s is not None and now_s - self.last_new_s > self.timeout_s

    def must_zero(self, now_s):
        return self.last_new_s is None or self.zero_bits or self.silent(now_s)


def fmt(values):
    return ",".join(f"{x:.6g}" for x in values)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bind", default="127.0.0.1", help="address to listen on")
    ap.add_argument("--port", type=int, default=48060, help="UDP port (0: pick a free one)")
    ap.add_argument("--watchdog-ms", type=float, default=3.0, help="zero after this long without a new seq")
    ap.add_argument("--count", type=int, default=0, help="stop after this many datagrams (0: never)")
    ap.add_argument("--timeout", type=float, default=0.0, help="stop after this many seconds (0: never)")
    args = ap.parse_args(argv)

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((args.bind, args.port))
    host, port = sock.getsockname()
    print(f"listening {host}:{port}", flush=True)

    wd = Watchdog(args.watchdog_ms / 1000.0)
    start = time.monotonic()
    datagrams = frames = rejected = zeroings = 0
    zeroed = True  # nothing seen yet: outputs are zero
    while True:
        now = time.monotonic()
        if args.timeout and now - start >= args.timeout:
            print(f"done datagrams={datagrams} frames={frames} rejected={rejected} zeroings={zeroings} timeout=1",
                  flush=True)
            return 2
        # Sleep until the next thing that can happen: a datagram, the watchdog deadline, the end.
        waits = [0.1]
        if not zeroed and wd.last_new_s is not None:
            waits.append(wd.last_new_s + wd.timeout_s - now)
        if args.timeout:
            waits.append(start + args.timeout - now)
        sock.settimeout(max(0.0005, min(waits)))
        try:
            data = sock.recv(65536)
        except socket.timeout:
            data = None
        now = time.monotonic()
        if data is not None:
            datagrams += 1
            try:
                frame = decode(data)
            except FrameError as e:
                rejected += 1
                print(f"reject reason={e.args[0]} bytes={len(data)}", flush=True)
            else:
                frames += 1
                new = wd.arrival(frame, now)
                print(
                    f"frame seq={frame['seq']} new={int(new)} force_n={fmt(frame['force_n'])} "
                    f"norm={frame['force_norm_n']:.6g} contact={frame['contact']} faults={frame['faults']:#x} "
                    f"method={frame['method']} channels={fmt(frame['amplitude'])} "
                    f"freq_hz={fmt(frame['frequency_hz']) if frame['flags'] & FLAG_FREQUENCY_VALID else '-'}",
                    flush=True,
                )
        must_zero = wd.must_zero(now)
        if must_zero and not zeroed:
            zeroings += 1
            if wd.zero_bits:
                print(f"zero reason=faults faults={wd.faults:#x}", flush=True)
            else:
                print(f"zero reason=watchdog silence_ms={(now - wd.last_new_s) * 1000:.1f}", flush=True)
            # A real device drives every actuator to zero here.
        elif not must_zero and zeroed:
            print(f"live seq={wd.last_seq}", flush=True)
        zeroed = must_zero
        if args.count and datagrams >= args.count:
            print(f"done datagrams={datagrams} frames={frames} rejected={rejected} zeroings={zeroings}", flush=True)
            return 0


if __name__ == "__main__":
    sys.exit(main())
