"""Micro-benchmarks of the bus layer (for `holocart perf`; also ``python -m bus.bench``).

* :func:`codec_bench`: µs per encode+decode of our compiled codecs vs cantools (encode with
  strict range checks off is not what the firmware would use, so cantools runs with its
  defaults: ``encode(..., strict=True)`` and ``decode(..., decode_choices=False)``).
* :func:`bus_bench`: µs per send+recv, one sender and one receiver, lockstep vs python-can's
  virtual bus, with a new payload every frame (the worst case for the bit-length cache) and with
  one repeated payload.
* :func:`bits_bench`: µs per :func:`bus.bits.frame_bits` call, cached and uncached.

Numbers are the best of ``repeat`` runs (least disturbed by other load on the machine).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import can


def _best(fn: Callable[[], None], n: int, repeat: int) -> float:
    """Best µs per operation of fn(), which performs n operations."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def _random_values(codec, rnd: random.Random) -> tuple:
    out = []
    for sp in codec.signals:
        lo, hi = (0, sp.raw_max) if sp.wrap else (sp.minimum, sp.maximum)
        out.append(rnd.randint(int(lo), int(hi)) if sp.is_int else rnd.uniform(lo, hi))
    return tuple(out)


def codec_bench(names: Sequence[str] | None = None, n: int = 5000, repeat: int = 5,
                seed: int = 1) -> list[dict[str, Any]]:
    """Per message kind (first message of each kind unless names given): µs per encode+decode."""
    from holocart.bus.codec import protocol

    proto = protocol()
    if names is None:
        seen, names = set(), []
        for c in proto:
            if c.kind not in seen:
                seen.add(c.kind)
                names.append(c.name)
    rnd = random.Random(seed)
    rows = []
    for name in names:
        c = proto[name]
        msg = proto.db.get_message_by_name(name)
        values = [_random_values(c, rnd) for _ in range(n)]
        dicts = [dict(zip(c.signal_names, v)) for v in values]
        enc, dec = c.encode_seq, c.decode_seq

        def ours():
            for v in values:
                dec(enc(v))

        def ref():
            for d in dicts:
                msg.decode(msg.encode(d), decode_choices=False)

        m = max(1, n // 5)
        dicts_short = dicts[:m]

        def ref_short():
            for d in dicts_short:
                msg.decode(msg.encode(d), decode_choices=False)

        ours_us = _best(ours, n, repeat)
        ref_us = _best(ref_short, m, repeat)
        rows.append({"message": name, "signals": len(c.signals), "ours_us": ours_us,
                     "cantools_us": ref_us, "speedup": ref_us / ours_us})
    return rows


def bus_bench(n: int = 20000, repeat: int = 5, seed: int = 2) -> dict[str, float]:
    """µs per send+recv pair: lockstep (new payloads, repeated payload) vs virtual."""
    from holocart.bus import lockstep
    from holocart.bus.codec import protocol
    from holocart.bus.lockstep import ManualClock

    c = protocol()["DriverFeedback_1"]
    rnd = random.Random(seed)
    fresh = [c.message_seq(_random_values(c, rnd)) for _ in range(n)]
    same = [fresh[0]] * n
    out: dict[str, float] = {}
    for label, msgs in (("lockstep_new_payload_us", fresh), ("lockstep_same_payload_us", same)):
        clock = ManualClock()
        name = f"bench-{label}"
        a = can.Bus(interface="lockstep", channel=name, clock=clock)
        b = can.Bus(interface="lockstep", channel=name, clock=clock)
        dt = 0.0002  # one frame per 200 µs: the wire is idle again at every send

        def run(a=a, b=b, msgs=msgs, clock=clock):
            lockstep.reset_channel(name)
            clock.set(0.0)
            send, recv = a.send, b.recv
            t = 0.0
            for m in msgs:
                send(m)
                t += dt
                clock.t = t
                recv()

        out[label] = _best(run, n, repeat)
        a.shutdown()
        b.shutdown()
    name = f"bench-virtual-{seed}"
    va = can.Bus(interface="virtual", channel=name)
    vb = can.Bus(interface="virtual", channel=name)

    def runv():
        send, recv = va.send, vb.recv
        for m in fresh:
            send(m)
            recv(0)

    out["virtual_us"] = _best(runv, n, repeat)
    va.shutdown()
    vb.shutdown()
    out["speedup_vs_virtual"] = out["virtual_us"] / out["lockstep_new_payload_us"]
    return out


def bits_bench(n: int = 20000, repeat: int = 5, seed: int = 3) -> dict[str, float]:
    """µs per frame_bits call for 8-byte frames: a payload seen before, and a fresh one."""
    from holocart.bus.bits import clear_cache, frame_bits, frame_bits_uncached

    rnd = random.Random(seed)
    payloads = [rnd.randbytes(8) for _ in range(n)]
    same = payloads[:1] * n

    def cached():
        for d in same:
            frame_bits(0x81, d)

    def fresh():
        clear_cache()
        for d in payloads:
            frame_bits(0x81, d)

    def uncached():
        for d in payloads:
            frame_bits_uncached(0x81, d)

    return {"frame_bits_cached_us": _best(cached, n, repeat),
            "frame_bits_new_payload_us": _best(fresh, n, repeat),
            "frame_bits_uncached_us": _best(uncached, n, repeat)}


def run_all(quick: bool = False) -> dict[str, Any]:
    n = 2000 if quick else 20000
    return {"codec": codec_bench(n=max(n // 4, 500), repeat=3 if quick else 5),
            "bus": bus_bench(n=n, repeat=3 if quick else 5),
            "bits": bits_bench(n=n, repeat=3 if quick else 5)}


def format_results(res: dict[str, Any]) -> str:
    lines = ["codec: µs per encode+decode (ours vs cantools)"]
    for r in res["codec"]:
        lines.append(f"  {r['message']:<20} {r['ours_us']:6.2f}  vs {r['cantools_us']:6.2f}  "
                     f"(x{r['speedup']:.1f})")
    if res["codec"]:
        ours = sum(r["ours_us"] for r in res["codec"]) / len(res["codec"])
        ref = sum(r["cantools_us"] for r in res["codec"]) / len(res["codec"])
        lines.append(f"  {'mean':<20} {ours:6.2f}  vs {ref:6.2f}  (x{ref / ours:.1f})")
    b = res["bus"]
    lines.append("bus: µs per send+recv")
    lines.append(f"  lockstep, new payload every frame  {b['lockstep_new_payload_us']:6.2f}")
    lines.append(f"  lockstep, repeated payload         {b['lockstep_same_payload_us']:6.2f}")
    lines.append(f"  python-can virtual                 {b['virtual_us']:6.2f}  "
                 f"(lockstep x{b['speedup_vs_virtual']:.1f} faster)")
    x = res["bits"]
    lines.append("frame_bits: µs per call (8-byte frame)")
    lines.append(f"  cached {x['frame_bits_cached_us']:.2f}, new payload {x['frame_bits_new_payload_us']:.2f}, "
                 f"uncached {x['frame_bits_uncached_us']:.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bus.bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer iterations")
    p.add_argument("--json", action="store_true", help="print JSON")
    args = p.parse_args(argv)
    res = run_all(quick=args.quick)
    if args.json:
        json.dump(res, sys.stdout, indent=2)
        print()
    else:
        print(format_results(res))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
