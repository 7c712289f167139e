#!/usr/bin/env python3
"""Local subscriber of the haptics runtime's 1 kHz ForceCommand over iceoryx2 shared memory.

Needs the official iceoryx2 Python bindings of the runtime's iceoryx2 version (0.10):

    python3 -m pip install 'iceoryx2==0.10.*'

The runtime publishes `ForceCommand` (runtime/src/contract.rs) on the service
`haptics/force/command`. Every run lives in an iceoryx2 *instance* whose file prefix is
`hx_<instance>_` (runtime/src/transport.rs), so pass the run's instance with --instance.

Prints one line per command and applies the device-side watchdog rule
(docs/display-protocol.md): zero if no NEW tick_seq for --watchdog-ms, or SHUTTING_DOWN set.

    command seq=… new=1 force_n=x,y,z contact=… faults=0x… method=…
    zero reason=watchdog silence_ms=…
    live seq=…
    done commands=N

Stops by itself after --count commands (exit 0) or --timeout seconds (exit 2).
"""

import argparse
import ctypes
import sys
import time

try:
    import iceoryx2 as iox2
except ImportError:  # pragma: no cover - depends on the machine
    sys.stderr.write("force_subscriber.py: the iceoryx2 Python bindings are missing: "
                     "python3 -m pip install 'iceoryx2==0.10.*'\n")
    sys.exit(3)

SERVICE = "haptics/force/command"
FAULT_SHUTTING_DOWN = 1 << 7
RESTART_WINDOW = 1024


class ForceCommand(ctypes.Structure):
    """ctypes mirror of `haptics::ForceCommand` (#[repr(C)], 304 bytes, 8-byte aligned).

    Field order, types and the type name must match runtime/src/contract.rs exactly, or iceoryx2
    refuses to connect (IncompatibleTypes)."""

    _fields_ = [
        ("tick_seq", ctypes.c_uint64),
        ("deadline_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
        ("force_n", ctypes.c_double * 3),
        ("raw_force_n", ctypes.c_double * 3),
        ("stiffness_n_per_m", ctypes.c_double * 4),
        ("contact", ctypes.c_uint32),
        ("method", ctypes.c_uint32),
        ("frame_capture_ns", ctypes.c_uint64),
        ("frame_seq", ctypes.c_uint64),
        ("kinematics_sample_ns", ctypes.c_uint64),
        ("kinematics_seq", ctypes.c_uint64),
        ("faults", ctypes.c_uint32),
        ("demo_id", ctypes.c_uint32),
        ("vision_contact", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("method_force_n", (ctypes.c_double * 3) * 6),
    ]

    @staticmethod
    def type_name() -> str:
        # The Rust side's #[type_name("haptics::ForceCommand")].
        return "haptics::ForceCommand"


assert ctypes.sizeof(ForceCommand) == 304, ctypes.sizeof(ForceCommand)
assert ctypes.alignment(ForceCommand) == 8


def open_subscriber(instance):
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(f"hx_{instance}_")
    node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)
    # The same service settings as runtime/src/transport.rs, so whichever side comes first
    # creates a service the other can open.
    service = (
        node.service_builder(iox2.ServiceName.new(SERVICE))
        .publish_subscribe(ForceCommand)
        .history_size(1)
        .subscriber_max_buffer_size(256)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(2)
        .max_subscribers(8)
        .enable_safe_overflow(True)
        .open_or_create()
    )
    return node, service.subscriber_builder().buffer_size(256).create()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--instance", default="main", help="the run's instance name (prefix hx_<instance>_)")
    ap.add_argument("--watchdog-ms", type=float, default=3.0)
    ap.add_argument("--count", type=int, default=0, help="stop after this many commands (0: never)")
    ap.add_argument("--timeout", type=float, default=0.0, help="stop after this many seconds (0: never)")
    args = ap.parse_args(argv)

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node, subscriber = open_subscriber(args.instance)
    print(f"subscribed {SERVICE} prefix=hx_{args.instance}_", flush=True)

    timeout_s = args.watchdog_ms / 1000.0
    start = time.monotonic()
    commands = 0
    last_seq = None
    last_new_s = None
    shutting_down = False
    zeroed = True
    while True:
        while True:
            sample = subscriber.receive()
            if sample is None:
                break
            c = sample.payload().contents
            # Copy out before the sample is released back to the publisher.
            seq, force_n = c.tick_seq, tuple(c.force_n)
            contact, faults, method = c.contact, c.faults, c.method
            del sample
            commands += 1
            now = time.monotonic()
            new = last_seq is None or seq > last_seq or last_seq - seq > RESTART_WINDOW
            if new:
                last_seq, last_new_s = seq, now
                shutting_down = bool(faults & FAULT_SHUTTING_DOWN)
            print(f"command seq={seq} new={int(new)} force_n={','.join(f'{f:.6g}' for f in force_n)} "
                  f"contact={contact} faults={faults:#x} method={method}", flush=True)
            if args.count and commands >= args.count:
                print(f"done commands={commands}", flush=True)
                return 0
        now = time.monotonic()
        must_zero = last_new_s is None or shutting_down or now - last_new_s > timeout_s
        if must_zero and not zeroed and last_new_s is not None:
            reason = "faults" if shutting_down else "watchdog"
            print(f"zero reason={reason} silence_ms={(now - last_new_s) * 1000:.1f}", flush=True)
        elif not must_zero and zeroed:
            print(f"live seq={last_seq}", flush=True)
        zeroed = must_zero
        if args.timeout and now - start >= args.timeout:
            print(f"done commands={commands} timeout=1", flush=True)
            return 2
        try:
            node.wait(iox2.Duration.from_micros(500))
        except iox2.NodeWaitFailure:  # SIGINT / SIGTERM
            print(f"done commands={commands}", flush=True)
            return 0


if __name__ == "__main__":
    sys.exit(main())
