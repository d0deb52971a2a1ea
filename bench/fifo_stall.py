"""``python -m bench.fifo_stall [--seconds S] [--no-shm]``: why the learner's transitions do not
wait in a zenoh FIFO channel that its loop polls (a diagnosis, not in ``make bench``).

A polled FIFO channel costs the receiver no Python per sample, but when it is full zenoh's
receive thread waits for the loop to take one. A learner's loop is away for a whole update.
This shows what that wait does to everything else, on a router of its own on loopback:

- the *receiver* session subscribes to bulk data with a FIFO channel of 4 samples that it
  never polls (a learner in a long update), and to a control key with a callback;
- a second session in the same process (*side*) subscribes to the same control key;
- the *sender* floods the bulk key with EXPERIENCE QoS (blocking, as actors send) for
  ``--seconds`` and, once a second, sends a report to a fourth session (*api*), which also
  sends a control message each second.

Each second it prints how many bulk puts have returned and what has arrived: control at the
receiver, control at the side session, the sender's reports at the api. At the end it drains
the channel and says whether new samples still reach it.
"""

from __future__ import annotations

import argparse
import threading
import time

from bench._common import client_settings, start_router

BULK, CONTROL, REPORT = "bench/stall/bulk", "bench/stall/control", "bench/stall/report"


def main(argv: list[str] | None = None) -> int:
    import zenoh

    from services.common.zenoh_bus import ZenohBus
    from shared.bus import qos

    parser = argparse.ArgumentParser(prog="python -m bench.fifo_stall", description=__doc__)
    parser.add_argument("--seconds", type=int, default=12)
    parser.add_argument("--no-shm", action="store_true", help="shared memory off")
    args = parser.parse_args(argv)
    shm = not args.no_shm
    router, router_process, router_stop = start_router(shm)
    buses = [ZenohBus(client_settings(router, shm)) for _ in range(4)]
    sender, receiver, side, api = buses
    try:
        channel = receiver.session.declare_subscriber(BULK, zenoh.handlers.FifoChannel(4))
        arrived: dict[str, list[float]] = {"receiver": [], "side": [], "api": []}
        for name, bus, key in ((
            ("receiver", receiver, CONTROL), ("side", side, CONTROL), ("api", api, REPORT)
        )):  # fmt: skip
            bus.subscribe(key, lambda _key, _payload, name=name: arrived[name].append(1.0))
        bulk = sender.publisher(BULK, qos.EXPERIENCE)
        report = sender.publisher(REPORT, qos.REPORTS)
        control = api.publisher(CONTROL, qos.CONTROL)
        for publisher in (bulk, report, control):
            if not publisher.wait_for_subscribers(10.0):
                raise TimeoutError("a subscription never reached the sender")
        time.sleep(0.5)  # every declaration settled
        puts = [0]
        flood_ends = time.monotonic() + args.seconds

        def flood() -> None:
            payload = b"x" * 70_000
            while time.monotonic() < flood_ends:
                bulk.put(payload)
                puts[0] += 1

        flooder = threading.Thread(target=flood, name="bench-flood", daemon=True)
        flooder.start()
        print(f"receiver's FIFO channel never polled; shared memory {'on' if shm else 'off'}")
        for second in range(1, args.seconds + 1):
            time.sleep(1.0)
            control.put(b"c")
            report.put(b"r")
            print(
                f"t={second:>2} s: bulk puts returned {puts[0]:>8}; arrived: control at the "
                f"receiver {len(arrived['receiver'])}, at the side session "
                f"{len(arrived['side'])}, reports at the api {len(arrived['api'])} "
                f"(of {second} each)",
                flush=True,
            )
        flooder.join(timeout=30.0)
        drained, drain_ends = 0, time.monotonic() + 3.0
        while time.monotonic() < drain_ends:
            if channel.try_recv() is None:
                time.sleep(0.001)
            else:
                drained += 1
        bulk.put(b"after")
        time.sleep(0.5)
        after = channel.try_recv() is not None
        print(f"drained {drained} samples; a bulk sample sent afterwards arrives: {after}")
        channel.undeclare()
    finally:
        for bus in buses:
            bus.close()
        router_stop.set()
        router_process.join(timeout=10.0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
