"""Checks of the servos on the bus against the robot file: who answers (IDs, model, firmware,
two servos on one ID), their EEPROM settings against what the runtime expects, supply voltage,
temperatures and alarms, and the time a round of feedback reads takes.

Reads only: READ instructions (the driver's ping is a READ of the model number and firmware),
never a WRITE, never torque, never a goal.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from hexbot.calibrate import eeprom
from hexbot.doctor.verdict import Verdict, fail, ok, warn
from hexbot.drivers import ax12
from hexbot.drivers.dynamixel import HELD_READ, Ax12Bus, Feedback, ServoInfo
from hexbot.errors import ServoCorrupt, ServoError, ServoTimeout
from hexbot.robot import Robot

MIN_OPERATING_VOLTAGE = 9.0  # V: the AX-12A's operating range is 9-12 V (ROBOTIS e-manual, AX-12A)
LOW_BATTERY_VOLTAGE = 10.5  # V: a 3S LiPo (11.1 V nominal) at ~3.5 V a cell, nearly empty
HOT_MARGIN = 10.0  # degrees C below the servo's temperature limit that earns a warning
CYCLES = 3  # rounds of feedback reads timed by check_bus_cycle
REPLY_TIMEOUT = 0.040
"""s the doctor's bus waits for a servo's reply: a reply held by an FTDI adapter at its factory
16 ms latency timer comes in time with room to spare, so a slow adapter shows as slow reads, not
as missing servos, nor as wrong settings (a reply that comes after its read gave up is taken for
the reply to the next read, of another register). A missing servo costs 0.28 s (three tries)."""
STRANGER_TIMEOUT = 0.004  # s for each ID the robot file does not list: 236 of them, nobody expected
TICK_RATE = 50.0  # Hz: the runtime's loop rate (hexbot.runtime.RuntimeConfig.rate)

SETTINGS = ("return_delay_time", "status_return_level", "cw_angle_limit", "ccw_angle_limit",
            "temperature_limit", "max_voltage_limit")
"""EEPROM registers read from every servo: what `hexbot servo setup` writes, and the limits that
the voltage and temperature checks compare with."""


@dataclass
class BusSurvey:
    """Who answered on the bus: the robot's servos by ID, and any others."""

    found: dict[int, ServoInfo] = field(default_factory=dict)  # robot's IDs that answered cleanly
    missing: list[int] = field(default_factory=list)  # robot's IDs nobody answered
    garbled: list[int] = field(default_factory=list)  # IDs answered only with broken packets: two servos on one ID
    strangers: list[ServoInfo] = field(default_factory=list)  # IDs the robot file does not list
    settings: dict[int, dict[str, int]] = field(default_factory=dict)  # SETTINGS of each found servo
    feedback: dict[int, Feedback] = field(default_factory=dict)


@dataclass(frozen=True)
class Commands:
    """How to spell the fixing commands for this bus: `hexbot servo setup --port P --robot F`."""

    port: str
    robot_option: str = ""  # " --robot FILE" when the doctor was given one

    def hexbot(self, command: str, *rest: str) -> str:
        return " ".join(["hexbot", command, f"--port {self.port}{self.robot_option}", *rest])


def survey(bus: Ax12Bus, robot: Robot, strangers: bool = True) -> BusSurvey:
    """Ping every servo of the robot file (with the bus's retries), then, with `strangers`, every
    other ID once, waiting STRANGER_TIMEOUT plus the adapter's latency timer (the bus adds it; an
    absent ID costs one timeout: ~1 s for the whole range).

    Two servos on one ID answer at the same instant and the host gets a garbled packet: the
    driver's ServoCorrupt after its retries is what tells them.
    """
    result = BusSurvey()
    for servo_id in robot.servo_ids:
        try:
            result.found[servo_id] = bus.ping(servo_id)
        except ServoTimeout:
            result.missing.append(servo_id)
        except ServoCorrupt:
            result.garbled.append(servo_id)
    if strangers:
        robot_timeout, bus.timeout = bus.timeout, STRANGER_TIMEOUT  # the bus adds the adapter's latency timer
        try:
            for servo_id in range(ax12.MAX_ID + 1):
                if servo_id in robot.servo_ids:
                    continue
                try:
                    result.strangers.extend(bus.scan([servo_id]))
                except ServoCorrupt:
                    result.garbled.append(servo_id)
        finally:
            bus.timeout = robot_timeout
    return result


def check_ids(found: BusSurvey, robot: Robot, commands: Commands) -> Verdict:
    """Every servo of the robot file answers at its ID, alone; no servo answers elsewhere."""
    check = "servo ids"
    problems = []
    if found.missing:
        problems.append("no answer from " + ", ".join(robot.describe_servo(i) for i in found.missing))
    if found.garbled:
        problems.append("garbled answers (two servos on one ID) from " +
                        ", ".join(robot.describe_servo(i) for i in found.garbled))
    if found.strangers:
        problems.append("servos the robot file does not list answer at ID " +
                        ", ".join(str(s.servo_id) for s in found.strangers))
    if not problems:
        return ok(check, f"all {len(robot.servo_ids)} servos of {robot.name} answer, each at its own ID")
    text = "; ".join(problems)
    if found.garbled:
        shared = found.garbled[0]
        return fail(check, text, f"connect only one of the servos answering to ID {shared} and give it its own ID: "
                    + commands.hexbot("servo set-id", str(shared), "NEW"))
    if found.missing and found.strangers:  # most likely a servo with the wrong ID
        return fail(check, text, commands.hexbot("servo set-id", str(found.strangers[0].servo_id),
                                                 str(found.missing[0])))
    if found.missing:
        return fail(check, text, f"check the power and the cable of {robot.describe_servo(found.missing[0])} "
                    f"(daisy chain order: a loose cable silences every servo behind it); "
                    + commands.hexbot("scan") + " lists who answers")
    return warn(check, text, "if one is a spare, unplug it; if it belongs to a joint, give it that joint's ID: "
                + commands.hexbot("servo set-id", str(found.strangers[0].servo_id), "NEW"))


def check_models(found: BusSurvey, robot: Robot) -> Verdict:
    """Every servo that answered is an AX-12A (model number 12): the driver's units and limits are
    the AX-12A's. Its firmware versions are listed, for reports."""
    check = "servo models"
    if not found.found:
        return fail(check, "no servo of the robot answered", None)
    wrong = {i: info for i, info in found.found.items() if info.model != ax12.MODEL_NUMBER}
    firmware = sorted({info.firmware for info in found.found.values()})
    if wrong:
        return fail(check, ", ".join(f"{robot.describe_servo(i)} is model {info.model}" for i, info in wrong.items())
                    + f", not an AX-12A ({ax12.MODEL_NUMBER})", "replace it with an AX-12A")
    return ok(check, f"{len(found.found)} AX-12A (model {ax12.MODEL_NUMBER}), firmware "
              + ", ".join(map(str, firmware)))


def read_settings(bus: Ax12Bus, found: BusSurvey) -> None:
    """Read SETTINGS from every servo that answered, into `found.settings`."""
    for servo_id in found.found:
        try:
            found.settings[servo_id] = {name: bus.read_register(servo_id, name) for name in SETTINGS}
        except ServoError:
            pass  # it answered its ping a moment ago; check_bus_cycle counts unanswered reads


def check_return_delay(found: BusSurvey, robot: Robot, commands: Commands) -> Verdict:
    """Return delay time 0: the factory 250 (500 us) makes every read 0.5 ms longer, a round of
    18 reads 12.5 ms instead of 3.5 ms (docs/facts.md)."""
    check = "return delay"
    slow = {i: s["return_delay_time"] for i, s in found.settings.items()
            if s["return_delay_time"] != eeprom.RETURN_DELAY}
    if not slow:
        return ok(check, f"{eeprom.RETURN_DELAY} us on all {len(found.settings)} servos")
    return fail(check, _by_value({i: f"{value} ({value * 2} us)" for i, value in slow.items()}, found, robot)
                + f"; the runtime wants {eeprom.RETURN_DELAY} (every reply at once; the factory setting is 250 = "
                "500 us)",
                commands.hexbot("servo setup"))


def check_status_return_level(found: BusSurvey, robot: Robot, commands: Commands) -> Verdict:
    """Status return level 2: the driver checks the reply of every write (level 1 answers READs
    only, level 0 PINGs only)."""
    check = "status return level"
    want = eeprom.STATUS_RETURN_LEVEL
    off = {i: s["status_return_level"] for i, s in found.settings.items() if s["status_return_level"] != want}
    if not off:
        return ok(check, f"{want} on all {len(found.settings)} servos")
    return fail(check, _by_value({i: str(value) for i, value in off.items()}, found, robot)
                + f"; the runtime wants {want} (every instruction answered)", commands.hexbot("servo setup"))


def check_angle_limits(found: BusSurvey, robot: Robot, commands: Commands) -> Verdict:
    """CW/CCW angle limits from the robot file's joint limits. Narrower than the joint's range,
    the servo refuses goals the runtime sends (fail); wider, the servo itself no longer stops a
    goal beyond the joint's limits (warn: the runtime still clamps every goal)."""
    check = "angle limits"
    narrow, wide = {}, {}
    for servo_id, settings in found.settings.items():
        want = eeprom.angle_limits(robot.joint_for_servo(servo_id))
        have = (settings["cw_angle_limit"], settings["ccw_angle_limit"])
        if have == want:
            continue
        (narrow if have[0] > want[0] or have[1] < want[1] else wide)[servo_id] = f"{have[0]}..{have[1]} ticks"
    if not narrow and not wide:
        return ok(check, f"the robot file's joint limits on all {len(found.settings)} servos")
    text = _by_value({**wide, **narrow}, found, robot)
    if narrow:
        return fail(check, f"narrower than the joint limits, the servo would refuse goals: {text}",
                    commands.hexbot("servo setup"))
    return warn(check, f"wider than the joint limits (as shipped: 0..1023), the servo does not guard them: {text}",
                commands.hexbot("servo setup"))


def read_feedback(bus: Ax12Bus, found: BusSurvey) -> None:
    """One feedback READ (position to temperature) of every servo that answered."""
    for servo_id in found.found:
        try:
            found.feedback[servo_id] = bus.read_feedback(servo_id)
        except ServoError:
            pass  # it answered a moment ago; check_bus_cycle counts unanswered reads


def check_voltage(found: BusSurvey, robot: Robot) -> Verdict:
    """The supply at the servos: below 9 V an AX-12A is out of its operating range, below ~10.5 V a
    3S LiPo is nearly empty, above its max voltage limit the servo flags an input voltage error."""
    check = "supply voltage"
    if not found.feedback:
        return fail(check, "no servo answered a feedback read", None)
    volts = {i: f.voltage for i, f in found.feedback.items()}
    low_id = min(volts, key=volts.get)
    high_id = max(volts, key=volts.get)
    text = f"lowest {volts[low_id]:.1f} V ({robot.describe_servo(low_id)}), highest {volts[high_id]:.1f} V"
    flagged = [i for i, f in found.feedback.items() if "input_voltage" in f.errors]
    too_high = [i for i in volts if volts[i] > _setting(found, i, "max_voltage_limit") * ax12.VOLTS_PER_UNIT]
    if volts[low_id] < MIN_OPERATING_VOLTAGE or too_high or flagged:
        return fail(check, text + (f"; input voltage error on {', '.join(map(str, flagged))}" if flagged else "")
                    + f"; an AX-12A runs on {MIN_OPERATING_VOLTAGE:g}-12 V", "charge or replace the battery, "
                    "or check the supply (11.1-12 V)")
    if volts[low_id] < LOW_BATTERY_VOLTAGE:
        return warn(check, text + "; a 3S LiPo this low is nearly empty", "charge the battery before walking")
    return ok(check, text)


def check_temperatures(found: BusSurvey, robot: Robot) -> Verdict:
    """Temperatures against each servo's limit (70 C as shipped): at the limit the servo shuts its
    torque off (alarm shutdown) mid-walk."""
    check = "temperatures"
    if not found.feedback:
        return fail(check, "no servo answered a feedback read", None)
    temps = {i: f.temperature for i, f in found.feedback.items()}
    hottest = max(temps, key=temps.get)
    limit = _setting(found, hottest, "temperature_limit")
    text = (f"{min(temps.values()):.0f} to {temps[hottest]:.0f} C (hottest: {robot.describe_servo(hottest)}; "
            f"limit {limit} C)")
    hot = [i for i, f in found.feedback.items()
           if "overheating" in f.errors or temps[i] >= _setting(found, i, "temperature_limit")]
    if hot:
        return fail(check, text + "; overheating: " + ", ".join(robot.describe_servo(i) for i in hot),
                    "let the servos cool with the torque off, then look for a leg that binds")
    if temps[hottest] >= limit - HOT_MARGIN:
        return warn(check, text, "let the servos cool before a long walk")
    return ok(check, text)


def check_alarms(found: BusSurvey, robot: Robot) -> Verdict:
    """Alarm bits in the servos' status packets (overload, overheating, input voltage): a servo in
    alarm shutdown has cut its own torque."""
    check = "servo alarms"
    alarms = {i: [e for e in f.errors if e in ax12.ALARMS] for i, f in found.feedback.items()}
    alarms = {i: e for i, e in alarms.items() if e}
    if not alarms:
        return ok(check, f"none on {len(found.feedback)} servos")
    return fail(check, "; ".join(f"{robot.describe_servo(i)}: {', '.join(e)}" for i, e in alarms.items()),
                "power-cycle the servos after removing the cause (a blocked joint, a low battery)")


def check_bus_cycle(bus: Ax12Bus, found: BusSurvey, latency_ms: int | None, commands: Commands) -> Verdict:
    """Time CYCLES rounds of one feedback READ per servo (no SYNC_WRITE: nothing moves), and say
    how many reads a tick of the runtime has room for."""
    check = "bus cycle"
    ids = list(found.found)
    if not ids:
        return fail(check, "no servo to read", None)
    unanswered = 0
    start = time.perf_counter()
    for _ in range(CYCLES):
        for servo_id in ids:
            try:
                bus.read_feedback(servo_id, retries=0)
            except ServoError:
                unanswered += 1
    elapsed = time.perf_counter() - start
    reads = CYCLES * len(ids)
    per_read = elapsed / reads
    period = 1.0 / TICK_RATE
    room = int(period / per_read)
    text = (f"{CYCLES} rounds of {len(ids)} feedback reads: {elapsed / CYCLES * 1e3:.1f} ms a round, "
            f"{per_read * 1e3:.2f} ms a read; a {TICK_RATE:g} Hz tick ({period * 1e3:g} ms) has room for ~{room}")
    if unanswered:
        return fail(check, text + f"; {unanswered} of {reads} reads got no clean reply",
                    "check the cables and connectors of the daisy chain")
    if room < len(ids):
        text += f", fewer than the {len(ids)} servos: each is read only every few ticks"
        # A return delay adds 0.5 ms at most: reads this slow wait elsewhere, in the adapter
        # (an FTDI adapter's latency timer; its sysfs file says how long, when there is one).
        if per_read < HELD_READ and any(s["return_delay_time"] for s in found.settings.values()):
            return warn(check, text, commands.hexbot("servo setup"))
        held = f"its latency timer is {latency_ms} ms" if latency_ms else "check its latency timer"
        return warn(check, text + f"; the adapter holds each reply ({held})",
                    "sudo tools/install_udev_rule.sh (an FTDI adapter's latency timer at 1 ms), or an adapter "
                    "without one (USB2AX)")
    return ok(check, text)


def _setting(found: BusSurvey, servo_id: int, name: str) -> int:
    """A servo's EEPROM setting as read, or the factory value if its read failed."""
    return found.settings.get(servo_id, {}).get(name, ax12.REGISTERS[name].default)


def _by_value(values: dict[int, str], found: BusSurvey, robot: Robot) -> str:
    """'250 (500 us) on all 18 servos' or '250 (500 us) on servo 3 (front_left.femur), ...':
    servos grouped by the value they hold, so a robot fresh from the factory reads in one line."""
    groups: dict[str, list[int]] = {}
    for servo_id, text in values.items():
        groups.setdefault(text, []).append(servo_id)
    parts = []
    for text, ids in groups.items():
        where = (f"all {len(ids)} servos" if len(ids) == len(found.found) > 1
                 else ", ".join(robot.describe_servo(i) for i in ids))
        parts.append(f"{text} on {where}")
    return "; ".join(parts)
