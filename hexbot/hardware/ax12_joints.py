"""The hardware boundary on a bus of Dynamixel AX-12A servos.

`Ax12Joints` turns the runtime's joint terms into what `hexbot.drivers.dynamixel.Ax12Bus` takes
(servo angles, register names, AX-12A units) and back. The bus may be a USB serial adapter on the
robot or a pseudo-terminal served by hexbot's servo emulator: this code cannot tell them apart.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np

from hexbot.drivers import ax12
from hexbot.errors import HexbotError, ServoError, ServoTimeout
from hexbot.hardware import JointFeedback, JointRead
from hexbot.hardware.joint_map import JointMap
from hexbot.robot import Robot

TORQUE_OFF_ROUNDS = 3
"""Broadcasts of torque off, each followed by reading back the servos not yet confirmed off."""


class ServoBus(Protocol):
    """What Ax12Joints needs of hexbot.drivers.dynamixel.Ax12Bus (tests may wrap one)."""

    def write_goals(self, ids: Sequence[int], angles: Sequence[float]) -> None: ...

    def read_feedback(self, servo_id: int, retries: int | None = None): ...

    def set_torque(self, ids: Sequence[int], enabled: bool) -> None: ...

    def write_register(self, servo_id: int, name: str, value: int) -> None: ...

    def read_register(self, servo_id: int, name: str) -> int: ...

    def disable_torque_all(self) -> None: ...


class Ax12Joints:
    """The robot's joints on AX-12A servos (see hexbot.hardware.Hardware).

    Every cycle() sends all goals in one SYNC_WRITE, then reads the feedback of `reads_per_tick`
    servos, round robin: AX-12A firmware has no SYNC_READ, and reading all 18 servos every 20 ms
    does not fit on a USB adapter (docs/facts.md). These reads never retry: a lost reply is
    reported, and the servo is asked again on its next turn.
    """

    def __init__(self, robot: Robot, bus: ServoBus, reads_per_tick: int = 6):
        self.robot = robot
        self.bus = bus
        self.map = JointMap.from_robot(robot)
        self.ids = list(robot.servo_ids)
        self.reads_per_tick = min(reads_per_tick, len(self.ids))
        self._index = {servo_id: i for i, servo_id in enumerate(self.ids)}
        self._next_read = 0

    def read_pose(self) -> np.ndarray:
        angles, missing = [], []
        for servo_id in self.ids:
            try:
                angles.append(self.bus.read_feedback(servo_id).position)
            except ServoError:
                missing.append(self.robot.describe_servo(servo_id))
        if missing:
            raise HexbotError(f"cannot start: {', '.join(missing)} did not answer; "
                              "check power and wiring, then run 'hexbot scan'")
        return self.map.to_joint(np.array(angles))

    def set_speed_cap(self, speed: float) -> None:
        # Moving Speed is a RAM register: nothing is written to EEPROM.
        units = ax12.speed_to_units(speed)
        for servo_id in self.ids:
            self.bus.write_register(servo_id, "moving_speed", units)

    def enable_torque(self, hold: np.ndarray) -> None:
        self.bus.write_goals(self.ids, self.map.to_servo(hold).tolist())
        self.bus.set_torque(self.ids, True)

    def cycle(self, goals: np.ndarray) -> list[JointRead]:
        self.bus.write_goals(self.ids, self.map.to_servo(goals).tolist())
        reads = []
        for _ in range(self.reads_per_tick):
            reads.append(self._read(self.ids[self._next_read]))
            self._next_read = (self._next_read + 1) % len(self.ids)
        return reads

    def disable_torque(self) -> list[int]:
        """Broadcast torque off (it reaches a silent servo too), then confirm servo by servo.

        Up to TORQUE_OFF_ROUNDS rounds, each broadcasting again and asking the servos not yet
        confirmed: one late answer (a noisy cable, a starved computer) must not leave a run
        reporting torque on, nor one lost broadcast a servo holding its pose.
        """
        unconfirmed = list(self.ids)
        for _ in range(TORQUE_OFF_ROUNDS):
            try:
                self.bus.disable_torque_all()
            except HexbotError:
                break  # the bus itself is gone: nothing more can be sent
            unconfirmed = [servo_id for servo_id in unconfirmed if not self._torque_is_off(servo_id)]
            if not unconfirmed:
                break
        return unconfirmed

    def _read(self, servo_id: int) -> JointRead:
        try:
            servo = self.bus.read_feedback(servo_id, retries=0)
        except ServoTimeout:
            return JointRead(servo_id, None, "silent")
        except ServoError:
            return JointRead(servo_id, None, "corrupt")
        i = self._index[servo_id]
        direction, offset = self.map.direction[i], self.map.offset[i]
        return JointRead(servo_id, JointFeedback(
            position=float((servo.position - offset) * direction),
            speed=float(servo.speed * direction),
            load=float(servo.load * direction),
            voltage=servo.voltage,
            temperature=servo.temperature,
            flags=servo.errors,
        ))

    def _torque_is_off(self, servo_id: int) -> bool:
        try:
            return self.bus.read_register(servo_id, "torque_enable") == 0
        except HexbotError:  # no answer, or the port lost after the broadcast went out
            return False
