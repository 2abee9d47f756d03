"""How the Xbus parser copes with a corrupted stream: intact frames recovered and lost, throughput.

1000 MTi-30-like MTData2 frames (hexbot's stream: packet counter, sample time, quaternion, rate of
turn, acceleration, free acceleration, status word, float32) with 1 % and 5 % of them hit by a bit
flip, a truncation or a corrupted length byte (a third each), fed to XbusParser in random chunk
sizes (1..256 bytes), for several seeds. An intact frame is recovered when the parser yields it
byte for byte; "spurious" counts yielded frames that were never sent.

    python tools/xbus_corruption.py [--seeds 20] [--repeat 5]
"""

from __future__ import annotations

import argparse
import math
import random
import time

from hexbot.drivers import xbus
from hexbot.drivers.xbus import Mid, XbusParser
from hexbot.imu.sample import euler_to_quat

FRAMES = 1000
FAULTS = ("flip", "truncate", "length")


def mti_frames(count: int, rng: random.Random) -> list[bytes]:
    """MTData2 frames as the MTi-30 sends them to hexbot, with varying readings."""
    frames = []
    for k in range(count):
        q = euler_to_quat(rng.gauss(0, 0.05), rng.gauss(0, 0.05), rng.uniform(-math.pi, math.pi))
        data = b"".join((
            xbus.encode_output("packet_counter", k & 0xFFFF),
            xbus.encode_output("sample_time_fine", 25 * k),
            xbus.encode_output("quaternion", q),
            xbus.encode_output("rate_of_turn", [rng.gauss(0, 0.5) for _ in range(3)]),
            xbus.encode_output("acceleration", [rng.gauss(0, 1), rng.gauss(0, 1), 9.81 + rng.gauss(0, 1)]),
            xbus.encode_output("free_acceleration", [rng.gauss(0, 1) for _ in range(3)]),
            xbus.encode_output("status_word", 3),
        ))
        frames.append(xbus.encode_frame(Mid.MTDATA2, data))
    return frames


def damage(frame: bytes, kind: str, rng: random.Random) -> bytes:
    data = bytearray(frame)
    if kind == "flip":
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif kind == "truncate":
        del data[rng.randrange(1, len(data)):]
    else:
        data[3] = rng.choice([v for v in range(256) if v != data[3]])
    return bytes(data)


def corrupted_stream(frames: list[bytes], share: float, rng: random.Random) -> tuple[bytes, set[int]]:
    """The frames with `share` of them damaged; returns the stream and the intact frames' indices."""
    hit = set(rng.sample(range(len(frames)), round(share * len(frames))))
    pieces = [damage(f, rng.choice(FAULTS), rng) if i in hit else f for i, f in enumerate(frames)]
    return b"".join(pieces), set(range(len(frames))) - hit


def chunks(stream: bytes, rng: random.Random) -> list[bytes]:
    out, position = [], 0
    while position < len(stream):
        size = rng.randint(1, 256)
        out.append(stream[position : position + size])
        position += size
    return out


def parse(pieces: list[bytes]) -> list[xbus.Frame]:
    parser, frames = XbusParser(), []
    for piece in pieces:
        frames += parser.feed(piece)
    return frames + parser.flush()


def run(share: float, seeds: int, repeat: int) -> None:
    recovered = lost = spurious = 0
    parse_time = parsed = 0.0
    for seed in range(seeds):
        rng = random.Random(seed)
        frames = mti_frames(FRAMES, rng)
        stream, intact = corrupted_stream(frames, share, rng)
        pieces = chunks(stream, rng)
        decoded = parse(pieces)
        sent = {frames[i] for i in intact}
        got = {f.encode() for f in decoded}
        recovered += len(sent & got)
        lost += len(sent - got)
        spurious += len(got - set(frames))
        begin = time.perf_counter()
        for _ in range(repeat):
            parsed += len(parse(pieces))
        parse_time += time.perf_counter() - begin
    hit = round(share * FRAMES) * seeds
    print(f"{share:4.0%} hit ({hit} of {FRAMES * seeds} frames over {seeds} seeds): "
          f"intact recovered {recovered}, lost {lost}, spurious {spurious}; "
          f"parser {parsed / parse_time:,.0f} frames/s ({parsed * len(frames[0]) / parse_time / 1e6:.1f} MB/s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=5, help="parses of each stream for the throughput")
    args = parser.parse_args()
    frame_size = len(mti_frames(1, random.Random(0))[0])
    print(f"{FRAMES} MTi-30-like frames of {frame_size} bytes, random chunks of 1..256 bytes")
    for share in (0.0, 0.01, 0.05):
        run(share, args.seeds, args.repeat)


if __name__ == "__main__":
    main()
