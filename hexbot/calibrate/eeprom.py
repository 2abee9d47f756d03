"""The EEPROM settings the runtime expects on every servo, writing them, and giving a servo its ID.

EEPROM survives power cycles and wears with writes, so nothing here writes without being asked:
`plan_setup` only reads, and lists the writes that would make each servo match; `apply_setup`
makes them. What the runtime wants:

- return delay time 0: every reply comes at once (the factory 500 us would make a bus cycle of
  18 reads 12.5 ms instead of 3.5 ms);
- CW/CCW angle limits from the joint limits in the robot file, so the servo itself refuses a goal
  beyond them (and, as they differ per joint, `--check` can tell a servo mounted in the wrong
  place by them);
- status return level 2: every instruction is answered, as the driver checks every write;
- the baud rate of the robot file (checked only: a servo written to another rate would vanish).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hexbot.drivers import ax12
from hexbot.errors import HexbotError, ServoCorrupt, ServoTimeout
from hexbot.robot import Joint, Robot

RETURN_DELAY = 0
STATUS_RETURN_LEVEL = 2
SETUP_REGISTERS = ("return_delay_time", "cw_angle_limit", "ccw_angle_limit", "status_return_level")


def baud_register(baudrate: int) -> int:
    """The Baud Rate register value for a bus speed: bps = 2,000,000 / (value + 1)."""
    value = round(2_000_000 / baudrate) - 1
    if not 0 <= value <= 254 or abs(2_000_000 / (value + 1) - baudrate) > 0.03 * baudrate:
        raise HexbotError(f"an AX-12A cannot run at {baudrate} bps; use 1000000")
    return value


def angle_limits(joint: Joint) -> tuple[int, int]:
    """CW and CCW angle limits (ticks) that let the servo reach exactly the joint's range.

    Rounded outward, so a goal the runtime clamped to a joint limit is never refused.
    """
    ends = sorted(joint.direction * angle + joint.offset for angle in (joint.lower, joint.upper))
    cw = math.floor(ax12.TICK_CENTER + ends[0] / ax12.RAD_PER_TICK + 1e-9)
    ccw = math.ceil(ax12.TICK_CENTER + ends[1] / ax12.RAD_PER_TICK - 1e-9)
    return max(0, cw), min(ax12.TICK_MAX, ccw)


def expected(joint: Joint) -> dict[str, int]:
    """The EEPROM values `servo setup` writes for this joint, by register name."""
    cw, ccw = angle_limits(joint)
    return {"return_delay_time": RETURN_DELAY, "cw_angle_limit": cw, "ccw_angle_limit": ccw,
            "status_return_level": STATUS_RETURN_LEVEL}


@dataclass(frozen=True)
class EepromWrite:
    """One register to rewrite on one servo."""

    joint: Joint
    register: str
    old: int
    new: int

    def row(self) -> str:
        return f"{self.joint.name:<20} id {self.joint.servo_id:3d}  {self.register:<20} {self.old:5d} -> {self.new:5d}"


def plan_setup(bus, robot: Robot) -> list[EepromWrite]:
    """The writes that would bring every servo's EEPROM to what the runtime expects (reads only).

    Values already right are left out: EEPROM wears with every write.
    """
    writes = []
    for joint in robot.joints:
        for register, value in expected(joint).items():
            present = bus.read_register(joint.servo_id, register)
            if present != value:
                writes.append(EepromWrite(joint, register, present, value))
    return writes


def apply_setup(bus, writes: list[EepromWrite]) -> None:
    """Make the writes of plan_setup. Only call it once the user has agreed to them."""
    for write in writes:
        bus.write_register(write.joint.servo_id, write.register, write.new)


def set_id(bus, old: int, new: int) -> None:
    """Give the servo answering to `old` the ID `new`, and confirm it answers there.

    Refuses (HexbotError, nothing written) when no servo answers to `old`, when two do, or when a
    servo already answers to `new`: writing then would put two servos on one ID.
    """
    for servo_id in (old, new):
        if not 0 <= servo_id <= ax12.MAX_ID:
            raise HexbotError(f"servo ids go 0..{ax12.MAX_ID}, got {servo_id}")
    if old == new:
        raise HexbotError(f"the servo already has ID {new}")
    try:
        bus.ping(new)
    except ServoTimeout:
        pass
    except ServoCorrupt:
        raise HexbotError(f"servos already answer to ID {new} (garbled: more than one); nothing written") from None
    else:
        raise HexbotError(f"a servo already answers to ID {new}: giving ID {old} the same would make two; "
                          "nothing written")
    try:
        bus.ping(old)
    except ServoTimeout:
        raise HexbotError(f"no servo answers to ID {old} on {bus.port}; check the cable, or find it with "
                          "'hexbot scan'") from None
    except ServoCorrupt:
        raise HexbotError(f"more than one servo answers to ID {old}: connect only the servo to change, "
                          "then run this again") from None
    try:
        bus.write_register(old, "id", new)
    except ServoTimeout:
        pass  # an AX-12A may answer the write under its new ID, which the SDK does not take as the reply
    try:
        bus.ping(new)
    except (ServoTimeout, ServoCorrupt):
        raise HexbotError(f"the servo took the write of ID {new} but does not answer to it; power-cycle it "
                          f"and run 'hexbot scan'") from None
