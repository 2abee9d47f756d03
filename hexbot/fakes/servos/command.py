"""`hexbot emulate servos`: its options (`add_arguments`) and `serve`, which emulates the servos
until SIGINT or SIGTERM and prints the device path first.

Light at import: hexbot.cli imports this to build its parser, so nothing here imports numpy or
pyserial at module level (numpy only when --trajectory asks for the body's odometry).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Sequence
from contextlib import ExitStack

from hexbot.drivers import ax12
from hexbot.errors import HexbotError
from hexbot.fakes.mounting import MOUNTING_FORMS, Mounting, parse_mounting
from hexbot.fakes.plant import KinematicPlant
from hexbot.fakes.process import wait_for_stop
from hexbot.fakes.servos.faults import FAULT_FORMS, parse_fault
from hexbot.fakes.servos.server import ServoEmulator
from hexbot.robot import load_robot


def parse_ids(text: str) -> tuple[int, ...]:
    """'1-18', '1,2,5' or '1-6,13' -> servo ids; raises HexbotError on anything else."""
    ids: list[int] = []
    for part in text.split(","):
        first, is_range, last = part.strip().partition("-")
        if not first.isdigit() or (is_range and not last.isdigit()):
            raise HexbotError(f"bad servo ids {text!r}: use a list like 1-18 or 1,2,5")
        low, high = int(first), int(last) if is_range else int(first)
        if not low <= high <= ax12.MAX_ID:
            raise HexbotError(f"bad servo ids {text!r}: ranges go low-high within 0..{ax12.MAX_ID}")
        ids.extend(range(low, high + 1))
    if len(set(ids)) != len(ids):
        raise HexbotError(f"bad servo ids {text!r}: an id is listed twice")
    return tuple(ids)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `hexbot emulate servos`."""
    parser.add_argument("--ids", help="servo ids to emulate, e.g. 1-18 or 1,2,5 (default: the robot's)")
    parser.add_argument("--robot", metavar="PATH", help="robot description file (default: the shipped phantomx.toml)")
    parser.add_argument("--wire-time", action="store_true", help="delay every answer as a 1 Mbps bus would")
    parser.add_argument(
        "--fault", metavar="SPEC", action="append", default=[], help=f"inject a fault, repeatable: {FAULT_FORMS}"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for dropped answers (default 0)")
    parser.add_argument("--trajectory", metavar="FILE.csv",
                        help="record the body's trajectory on the floor, from the legs' odometry, to this CSV")
    parser.add_argument("--mounting", metavar="SPEC",
                        help="servos mounted off the shipped robot description (the fake robot's design): "
                        "horn offsets in ticks and mirrored servos, "
                        f"{MOUNTING_FORMS}; e.g. 3:+25,5:mirrored, or random:7 for offsets up to "
                        "+-40 ticks on every servo and 3 mirrored (default: exactly as the file says)")
    parser.add_argument("--pose", choices=("centre", "reference"), default="centre",
                        help="where the limp joints start: every servo at its centre, or the robot in "
                        "the calibration reference pose (docs/calibration.md); default: centre")


def serve(args: argparse.Namespace) -> int:
    """Emulate the servos until SIGINT or SIGTERM; the device path is the first line on stdout."""
    ids = parse_ids(args.ids) if args.ids else load_robot(args.robot).servo_ids
    schedule = [parse_fault(spec) for spec in args.fault]
    # The fake robot is built as the shipped description says, whatever file a run believes
    # (--robot): a calibrated file must not move the joints of the robot it was measured on.
    design = load_robot()
    mounting = None
    if set(ids) == set(design.servo_ids):
        mounting = parse_mounting(args.mounting, design) if args.mounting else Mounting.build(design)
    elif args.mounting or args.pose != "centre" or args.trajectory:
        raise HexbotError(f"--mounting, --pose and --trajectory need the servos of {design.source} "
                          f"(ids {sorted(design.servo_ids)})")
    plant = KinematicPlant(ids, _initial_pose(args.pose, mounting) if mounting else None)
    stop_signals = {signal.SIGINT, signal.SIGTERM}
    # Block the signals before the serving thread starts (it inherits the mask) and wait for them
    # here: no handler can race with the start-up, and either signal ends the loop cleanly.
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)
    try:
        with ExitStack() as stack:
            emulator = stack.enter_context(ServoEmulator(ids, plant, wire_time=args.wire_time, schedule=schedule,
                                                         seed=args.seed, poll=True, mounting=mounting))
            if args.trajectory:
                stack.enter_context(_body_trajectory(emulator, design, args.trajectory))
            print(emulator.device, flush=True)
            print(_describe(emulator, args.fault), file=sys.stderr, flush=True)
            if args.mounting:
                print(f"mounting: {mounting.describe()}", file=sys.stderr, flush=True)
            wait_for_stop(stop_signals)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
    return 0


def _body_trajectory(emulator: ServoEmulator, design, path: str):
    """Samples the plant into the body's odometry (hexbot.fakes.body), written to `path` as it goes."""
    import numpy as np  # numpy: only when asked

    from hexbot.fakes.body import LegOdometry, TrajectoryRecorder

    def sample():
        now, joint_angles = emulator.sample_joints()
        return now, np.asarray(joint_angles)

    return TrajectoryRecorder(sample, LegOdometry(design), path, clock=time.monotonic)


def _initial_pose(pose: str, mounting: Mounting) -> dict[int, float]:
    """Servo angles by id of the limp robot at start: {} for every servo at its centre."""
    if pose == "centre":
        return {}
    from hexbot.calibrate.reference import reference_angle

    return {servo_id: mounting.servo_angle(servo_id, reference_angle(servo.joint.rsplit(".", 1)[1]))
            for servo_id, servo in mounting.servos.items()}


def _describe(emulator: ServoEmulator, faults: Sequence[str]) -> str:
    timing = "wire time at 1 Mbps" if emulator.wire_time else "instant answers"
    fault_text = f", faults {' '.join(faults)}" if faults else ""
    ids = ",".join(map(str, emulator.ids))
    servos = f"{len(emulator.ids)} AX-12A servos (ids {ids})"
    return f"emulating {servos} on {emulator.device}, {timing}{fault_text}; Ctrl-C to stop"
