"""`hexbot run`: walk a gait on the robot or on the built-in fake robot (hexbot.assembly does the work)."""

from __future__ import annotations

from pathlib import Path

from hexbot.cli.options import (EXIT_FAULT, EXIT_OK, adapter_latency_ms, add_servo_bus, check_parent, positive_float,
                                warn)

BACKEND_NAMES = ("fake", "hardware", "sim")  # hexbot.assembly.BACKENDS, named here so --help needs no import


def register(commands) -> None:
    run = commands.add_parser("run", help="run a gait on the robot or on the built-in fake robot",
                              description="Run a gait: read the present pose, enable torque, ramp to the gait, "
                              "walk, then sit down and disable torque. Ctrl-C stops safely; a second Ctrl-C "
                              "disables torque at once.")
    run.add_argument("--gait", default="ik", help="gait to run: ik (the IK tripod, default) or cpg "
                     "(a learned CPG, see --model)")
    run.add_argument("--model", type=Path, help="--gait cpg: the TorchScript CPG file from 'hexbot "
                     "train' (default: the model that ships with hexbot)")
    run.add_argument("--backend", choices=BACKEND_NAMES, default="fake",
                     help="fake: start the servo and IMU emulators on pseudo-terminals; hardware: the robot "
                     "on --port; sim: the simulated robot (MuJoCo, the sim extra) behind the same emulators "
                     "(default: fake)")
    add_servo_bus(run, port_required=False)
    run.add_argument("--duration", type=positive_float, default=10.0,
                     help="seconds of walking, not counting the start and stop ramps (default: 10)")
    run.add_argument("--rate", type=positive_float, default=50.0, help="loop rate in Hz (default: 50)")
    run.add_argument("--report", type=Path, help="write a JSON report of the run to this file")
    run.add_argument("--log", type=Path, metavar="FILE.mcap", help="log the run to this MCAP file "
                     "(joints, IMU, loop timing, servo health; see docs/telemetry.md)")
    imu = run.add_argument_group("IMU")
    imu.add_argument("--imu-port", help="hardware: serial port of the XSens MTi, e.g. /dev/ttyUSB1; the report "
                     "gains the paper's stability indicators over the walk (the fake backend always emulates one)")
    imu.add_argument("--imu-baudrate", type=int, default=115_200, help="IMU baud rate (default: 115200)")
    imu.add_argument("--imu-rate", type=int, default=100, help="IMU sample rate in Hz (default: 100)")
    fake = run.add_argument_group("the fake and the simulated robot (--backend fake, sim)")
    fake.add_argument("--fault", action="append", default=[], metavar="SPEC",
                      help="inject a servo fault, e.g. silent:7@10 (servo 7 goes silent 10 s after start); "
                      "repeatable, see 'hexbot emulate servos --help'")
    fake.add_argument("--wire-time", action="store_true", help="delay replies as a 1 Mbps bus would")
    fake.add_argument("--adapter-latency", type=adapter_latency_ms, default=0.0, metavar="MS",
                      help="--backend fake: put an emulated FTDI USB adapter with this latency timer (1 to 255 ms) "
                      "between the run and the servos (default 0: none)")
    fake.add_argument("--mounting", metavar="SPEC", help="servos mounted off the robot file (horn offsets, "
                      "mirrored servos), e.g. random:7; see 'hexbot emulate servos --help'")
    fake.add_argument("--video", type=Path, help="after the run, film the walk (an AprilTag on the robot's back; "
                      "fake: a synthetic camera, sim: rendered by MuJoCo) into this .mp4, .avi or .mkv, with the "
                      "ground truth beside it, for 'hexbot track' (see docs/tracking.md)")
    fake.add_argument("--camera", type=Path, help="--video: the camera's intrinsics, ROS camera_info YAML "
                      "(default: the backend's own camera, written beside the video)")
    sim = run.add_argument_group("the simulated robot (--backend sim)")
    sim.add_argument("--fast", action="store_true", help="a simulated clock: the world advances only while the "
                     "loop sleeps, as fast as the machine allows, the same for a seed every time (deadlines and "
                     "jitter are then not measured)")
    sim.add_argument("--seed", type=int, default=0, help="the world's draw: start pose, floor friction and servo "
                     "figures varied within stated bounds (default 0: the nominal world; docs/simulation.md)")
    run.set_defaults(handler=cmd_run)


def cmd_run(args) -> int:
    from hexbot.assembly import RunSpec, run
    from hexbot.cli.status import status_for

    check_parent("--report", args.report)
    check_parent("--log", args.log)
    spec = RunSpec(gait=args.gait, model=args.model, backend=args.backend, port=args.port, robot=args.robot,
                   baudrate=args.baudrate, duration=args.duration, rate=args.rate, log=args.log,
                   imu_port=args.imu_port, imu_baudrate=args.imu_baudrate, imu_rate=args.imu_rate,
                   faults=tuple(args.fault), wire_time=args.wire_time, mounting=args.mounting,
                   adapter_latency=args.adapter_latency / 1000.0,
                   video=args.video, camera=args.camera, fast=args.fast, seed=args.seed)
    outcome = run(spec, warn=warn, status=status_for())  # the live line on stderr, when it is a terminal
    for message in outcome.warnings:
        warn(message)
    if args.report:
        outcome.save_report(args.report)
    print(outcome.report.summary_line())
    if outcome.lines:
        print("\n".join(outcome.lines))
    return EXIT_FAULT if outcome.report.failed else EXIT_OK
