"""Messages of every kind a command stream may carry, for the fuzz tests: random bytes, commands
in and out of range, NaN and Infinity, huge numbers, lines over the limit, deep nesting, cut or
doubled messages, random JSON values."""

from __future__ import annotations

import json
import random

from hexbot.command.stream import MAX_LINE

KEYS = ["vx", "vy", "wz", "height", "roll", "pitch"]


def random_value(rng: random.Random, depth: int = 0):
    kind = rng.randrange(10 if depth < 4 else 6)
    if kind == 0:
        return rng.uniform(-0.3, 0.3)  # some in range, some beyond
    if kind == 1:
        return rng.choice([0, 1, -1, 10 ** rng.randrange(400), -(10 ** rng.randrange(400)), 1e308, -1e-308, 5e-324])
    if kind == 2:
        return rng.choice([True, False, None])
    if kind == 3:
        return "".join(chr(rng.randrange(0x20, 0x2FFF)) for _ in range(rng.randrange(8)))
    if kind == 4:
        return rng.uniform(-1e6, 1e6)
    if kind == 5:
        return rng.gauss(0, 0.05)
    if kind in (6, 7):
        return [random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
    return {rng.choice(KEYS + ["x", "", "VX", "vx "]): random_value(rng, depth + 1) for _ in range(rng.randrange(4))}


def random_line(rng: random.Random) -> bytes:
    kind = rng.randrange(9)
    if kind == 0:  # random bytes, newlines left out (a line is what comes between them)
        return bytes(rng.randrange(256) for _ in range(rng.randrange(200))).replace(b"\n", b"")
    if kind == 1:  # a command, maybe in range
        return json.dumps({key: rng.gauss(0, 0.05) for key in rng.sample(KEYS, rng.randrange(7))}).encode()
    if kind == 2:  # NaN and Infinity literals, huge exponents
        literal = rng.choice(["NaN", "Infinity", "-Infinity", "1e999", "-1e400", "1" + "0" * 350, "1E+9999"])
        return f'{{"{rng.choice(KEYS)}": {literal}}}'.encode()
    if kind == 3:  # very long lines, over the limit and just under it
        size = rng.choice([MAX_LINE - 20, MAX_LINE + 1, 10 * MAX_LINE, rng.randrange(2 * MAX_LINE)])
        return b'{"vx": 0.01' + b" " * size + b"}"
    if kind == 4:  # deep nesting
        depth = rng.randrange(1, 3000)
        return (b'{"vx": ' * depth)[:MAX_LINE] + b"1" + b"}" * depth
    if kind == 5:  # a good message cut short or doubled
        text = json.dumps({"vx": 0.01, "wz": 0.02})
        return (text[:rng.randrange(len(text))] if rng.random() < 0.5 else text * 2).encode()
    return json.dumps(random_value(rng)).encode()  # random JSON values, objects nested in them
