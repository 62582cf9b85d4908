"""Encode and decode time of one INS sample (3 MAVLink v2 messages), median of runs.

    python bench/bench_mavlink.py [--samples N] [--runs R]

Encode and decode are the codec's fast path (its own structs and CRC).
Decode is timed two ways: one feed() per sample (as a link delivers them)
and the whole stream in one feed(). The references are pymavlink on the same
messages: pack() of the decoded messages (the same bytes, checked) and
parse_buffer() of the same bytes (framing, CRC and unpacking only).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bus_schemas.mavlink_ins import InsDecoder, InsEncoder
from isp_hil.core.ins_sample import InsSample


def make_samples(n: int) -> list[InsSample]:
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        q = rng.normal(size=4)
        out.append(
            InsSample(
                t=k * 0.005,
                q=q / np.linalg.norm(q),
                gyro=rng.normal(0.0, 0.5, 3),
                accel=rng.normal(0.0, 1.0, 3) + [0.0, 0.0, 9.81],
                position=rng.normal(0.0, 20.0, 3),
                velocity=rng.normal(0.0, 3.0, 3),
            )
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    samples = make_samples(args.samples)
    n = len(samples)
    times: dict[str, list[float]] = {
        "encode": [],
        "decode, one feed per sample": [],
        "decode, one feed for all": [],
        "pymavlink pack only": [],
        "pymavlink parse_buffer only": [],
    }
    for _ in range(args.runs):
        enc = InsEncoder()
        t0 = time.perf_counter()
        chunks = [enc.encode(s) for s in samples]
        times["encode"].append(time.perf_counter() - t0)

        dec = InsDecoder()
        t0 = time.perf_counter()
        got = [s for c in chunks for s in dec.feed(c)]
        times["decode, one feed per sample"].append(time.perf_counter() - t0)
        assert len(got) == n and dec.rejected == 0

        stream = b"".join(chunks)
        dec = InsDecoder()
        t0 = time.perf_counter()
        got = dec.feed(stream)
        times["decode, one feed for all"].append(time.perf_counter() - t0)
        assert len(got) == n

        mav = mavlink.MAVLink(None)
        t0 = time.perf_counter()
        msgs = [m for c in chunks for m in mav.parse_buffer(c) or ()]
        times["pymavlink parse_buffer only"].append(time.perf_counter() - t0)
        assert len(msgs) == 3 * n

        sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_IMU)
        t0 = time.perf_counter()
        packed = []
        for m in msgs:
            packed.append(m.pack(sender))
            sender.seq = (sender.seq + 1) % 256
        times["pymavlink pack only"].append(time.perf_counter() - t0)
        assert b"".join(packed) == stream

    size = len(b"".join(chunks)) / n
    print(f"INS sample = 3 MAVLink v2 messages, {size:.0f} bytes on average")
    print(f"{n} samples, median of {args.runs} runs, per sample:")
    for name, values in times.items():
        print(f"  {name:30s} {statistics.median(values) / n * 1e6:7.1f} us")


if __name__ == "__main__":
    main()
