"""The `hexbot` command.

Heavy modules (numpy, the driver, torch for a CPG gait) are imported inside the commands that use
them, so `hexbot --help` answers at once on the robot's small computer.

Exit codes: 0 done (a stop asked for with Ctrl-C or SIGTERM included), 1 a run that ended on a
fault or a bus error (the robot was still brought to rest), 2 bad input (a one-line message, never
a traceback), 130 stopped at once by a second Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from contextlib import ExitStack
from dataclasses import asdict
from pathlib import Path

EXIT_FAULT, EXIT_USAGE, EXIT_ABORTED = 1, 2, 130


class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors on one line like every other hexbot error."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hexbot", description="Drive an 18-servo hexapod: run gaits, scan the "
                     "servo bus, emulate the robot.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run a gait on the robot or on the built-in fake robot",
                         description="Run a gait: read the present pose, enable torque, ramp to "
                         "the gait, walk, then sit down and disable torque. Ctrl-C stops safely; "
                         "a second Ctrl-C disables torque at once.")
    run.add_argument("--gait", default="ik", help="gait to run: ik (the IK tripod, default) or cpg "
                     "(a learned CPG, see --model)")
    run.add_argument("--model", type=Path, help="--gait cpg: the TorchScript CPG file from 'hexbot "
                     "train' (default: the model that ships with hexbot)")
    run.add_argument("--backend", choices=("fake", "hardware"), default="fake",
                     help="fake: start the servo emulator on a pseudo-terminal; hardware: the robot "
                     "on --port (default: fake)")
    run.add_argument("--port", help="serial port of the servo bus, e.g. /dev/ttyUSB0 (hardware)")
    run.add_argument("--duration", type=_positive_float, default=10.0,
                     help="seconds of walking, not counting the start and stop ramps (default: 10)")
    run.add_argument("--rate", type=_positive_float, default=50.0, help="loop rate in Hz (default: 50)")
    run.add_argument("--report", type=Path, help="write a JSON report of the run to this file")
    run.add_argument("--log", type=Path, metavar="FILE.mcap", help="log the run to this MCAP file "
                     "(joints, IMU, loop timing, servo health; see docs/telemetry.md)")
    run.add_argument("--robot", type=Path, help="robot description file (default: the shipped "
                     "calibration/phantomx.toml)")
    run.add_argument("--fault", action="append", default=[], metavar="SPEC",
                     help="fake backend only: inject a servo fault, e.g. silent:7@10 (servo 7 goes "
                     "silent 10 s after start); repeatable, see 'hexbot emulate servos --help'")
    run.add_argument("--wire-time", action="store_true",
                     help="fake backend only: delay replies as a 1 Mbps bus would")
    run.add_argument("--mounting", metavar="SPEC", help="fake backend only: servos mounted off the robot file "
                     "(horn offsets, mirrored servos), e.g. random:7; see 'hexbot emulate servos --help'")
    run.add_argument("--imu-port", help="serial port of the XSens MTi: the report gains the paper's "
                     "stability indicators over the walk (the fake backend always emulates one)")
    run.add_argument("--imu-baudrate", type=int, default=115_200, help="IMU baud rate (default: 115200)")
    run.add_argument("--imu-rate", type=int, default=100, help="IMU sample rate in Hz (default: 100)")
    run.add_argument("--video", type=Path, help="fake backend only: after the run, film the walk (an AprilTag "
                     "on the robot's back, seen by a synthetic camera) into this .mp4, .avi or .mkv, with the "
                     "ground truth beside it, for 'hexbot track' (see docs/tracking.md)")
    run.add_argument("--camera", type=Path, help="--video: the camera's intrinsics, ROS camera_info YAML "
                     "(default: 1280x720, f = 1000 px, written beside the video)")
    run.set_defaults(handler=cmd_run)

    scan = sub.add_parser("scan", help="list the servos that answer on a port")
    scan.add_argument("--port", required=True, help="serial port, e.g. /dev/ttyUSB0")
    scan.add_argument("--baudrate", type=int, default=1_000_000, help="bus speed (default: 1000000)")
    scan.add_argument("--robot", type=Path, help="robot description, to name the joints found")
    scan.add_argument("--json", action="store_true", help="print JSON instead of a table")
    scan.set_defaults(handler=cmd_scan)

    record = sub.add_parser("record-ik", help="record the IK gait's joint signals as a CPG training set",
                            description="Record 5 cycles of the IK tripod gait at 2350 points, normalize "
                            "each joint to [0, 1], smooth with a Gaussian, downsample by 3, and save "
                            "them with the per-joint ranges (an .npz file).")
    record.add_argument("--out", type=Path, required=True, help="dataset file to write (.npz)")
    record.add_argument("--robot", type=Path, help="robot description file")
    record.set_defaults(handler=cmd_record_ik)

    train = sub.add_parser("train", help="learn a CPG from an IK dataset and export it (TorchScript)",
                           description="Train the CPG in three inductive phases (one unit, six legs, "
                           "the whole robot) to imitate the IK gait, write the model and its training "
                           "report (.json next to it), and, if asked, figures.")
    train.add_argument("--dataset", type=Path, required=True, help="IK dataset from 'hexbot record-ik' (.npz)")
    train.add_argument("--out", type=Path, required=True, help="CPG model file to write (.pt)")
    train.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    train.add_argument("--figures", type=Path, help="directory for the figures (PNG; needs matplotlib)")
    train.add_argument("--quiet", action="store_true", help="no progress display")
    train.set_defaults(handler=cmd_train)

    emulate = sub.add_parser("emulate", help="run an emulated device for other tools to talk to")
    devices = emulate.add_subparsers(dest="device", required=True, parser_class=_Parser)
    servos = devices.add_parser("servos", help="18 AX-12A servos speaking Protocol 1.0 on a "
                                "pseudo-terminal; prints its path first, serves until Ctrl-C")
    from hexbot.fakes.servos import command as servo_emulator  # light: pyserial-free, numpy-free

    servo_emulator.add_arguments(servos)
    servos.set_defaults(handler=lambda args: servo_emulator.serve(args))
    from hexbot.fakes import imu_emulator  # light: stdlib and the Xbus codec

    imu_device = devices.add_parser("imu", help="an XSens MTi-30 speaking Xbus on a pseudo-terminal; "
                                    "prints its path first, serves until Ctrl-C")
    imu_emulator.add_arguments(imu_device)
    imu_device.set_defaults(handler=lambda args: imu_emulator.serve(args))

    from hexbot.imu_cli import add_imu_arguments, cmd_imu  # heavy imports inside cmd_imu

    imu = sub.add_parser("imu", help="what the XSens MTi on a port is, and a summary of its stream")
    add_imu_arguments(imu)
    imu.set_defaults(handler=cmd_imu)

    from hexbot import camera_cli  # light: argparse only; cv2 is imported when the command runs

    track = sub.add_parser("track", help=camera_cli.TRACK_HELP, description=camera_cli.TRACK_DESCRIPTION)
    camera_cli.add_track_arguments(track)
    calibrate = sub.add_parser("calibrate-camera", help=camera_cli.CALIBRATE_HELP,
                               description=camera_cli.CALIBRATE_DESCRIPTION)
    camera_cli.add_calibrate_camera_arguments(calibrate)

    from hexbot import calibrate_cli  # light: argparse only

    calibrate_cli.add_calibrate_parser(sub)
    calibrate_cli.add_servo_parser(sub)

    from hexbot.telemetry import cli as telemetry_cli  # light: mcap and matplotlib load when they run

    telemetry_cli.add_report_arguments(sub.add_parser("report", help=telemetry_cli.REPORT_HELP,
                                                      description=telemetry_cli.REPORT_DESCRIPTION))
    telemetry_cli.add_plot_arguments(sub.add_parser("plot", help=telemetry_cli.PLOT_HELP,
                                                    description=telemetry_cli.PLOT_DESCRIPTION))
    return parser


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from hexbot.errors import HexbotError

    try:
        code = args.handler(args)
        sys.stdout.flush()  # so that a reader gone away is told below, not at interpreter exit
        return code
    except HexbotError as e:
        print(f"hexbot: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        done = "; torque disabled" if args.command == "run" else ""
        print(f"hexbot: stopped at once{done}", file=sys.stderr)
        return EXIT_ABORTED
    except BrokenPipeError:
        # The reader of our output went away (`hexbot scan | head`): stop writing, no traceback.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAULT


def cmd_run(args) -> int:
    from hexbot.drivers.dynamixel import Ax12Bus
    from hexbot.errors import HexbotError
    from hexbot.gaits import make_gait
    from hexbot.robot import load_robot
    from hexbot.runtime import Runtime, RuntimeConfig, stop_on_signals

    robot = load_robot(args.robot)
    if args.model and args.gait != "cpg":
        raise HexbotError("--model applies to --gait cpg only")
    gait = make_gait(args.gait, robot, **({"model": args.model} if args.model else {}))
    for option, path in (("--report", args.report), ("--log", args.log)):
        if path and not path.parent.is_dir():
            raise HexbotError(f"{option} {path}: no such directory {path.parent}")
    if args.backend == "hardware" and not args.port:
        raise HexbotError("--backend hardware needs --port, e.g. --port /dev/ttyUSB0")
    if args.backend == "hardware" and (args.fault or args.wire_time or args.mounting):
        raise HexbotError("--fault, --wire-time and --mounting apply to --backend fake only")
    video = None
    if args.video or args.camera:
        from hexbot.fakes.run_video import RunVideo

        video = RunVideo.prepare(args.backend, args.video, args.camera)

    with ExitStack() as stack:
        port = args.port if args.backend == "hardware" else _start_emulator(args, stack, video)
        bus = stack.enter_context(Ax12Bus(port, robot.baudrate, names=robot.servo_names))
        _warn_latency_timer(bus)
        imu = _open_imu(args, stack)
        stability = _StabilityOverWalk(imu, FAKE_IMU_BODY if args.backend == "fake" else None) if imu else None
        log = _open_log(args, robot, gait, port, imu, stack) if args.log else None
        runtime = Runtime(robot, gait, bus, RuntimeConfig(rate=args.rate),
                          on_phase=_tell_each(stability, video), on_tick=log.put if log else None)
        with stop_on_signals(runtime):
            report = runtime.run(args.duration, gait_name=args.gait)
        if stability:
            stability.finish()

    summary = report.to_dict()
    summary.update(backend=args.backend, port=port, robot=robot.source, bus=asdict(bus.stats))
    if stability:
        summary["imu"] = stability.summary(imu)
    if log:
        log.close(summary)
        if log.stats.error or log.stats.dropped:
            print(f"hexbot: warning: the log {args.log} is incomplete: "
                  f"{log.stats.error or f'{log.stats.dropped} records dropped'}", file=sys.stderr)
    if args.report:
        args.report.write_text(json.dumps(summary, indent=2) + "\n")
    print(_summary_line(report))
    if video:
        print("\n".join(video.render()))  # after the run: the emulator has written the whole trajectory
    return EXIT_FAULT if report.failed else 0


def _tell_each(*listeners):
    """One phase listener for the runtime that tells each of `listeners` (None ones skipped)."""
    present = [listener for listener in listeners if listener is not None]

    def tell(phase: str) -> None:
        for listener in present:
            listener(phase)

    return tell


def _open_log(args, robot, gait, port, imu, stack: ExitStack):
    """The run's MCAP log (hexbot.telemetry); cmd_run closes it with the run's report."""
    from hexbot.telemetry.writer import open_run_log

    log = open_run_log(args.log, robot, args.gait, gait, args.model, rate_hz=args.rate,
                       duration_s=args.duration, backend=args.backend, port=port)
    # A run ended by an exception still leaves a closed, indexed log (without a run report).
    stack.push(lambda exc_type, *_: log.close() if exc_type else None)
    if imu:
        log.follow_imu(imu)
    return log


def _start_emulator(args, stack: ExitStack, video=None) -> str:
    from hexbot.fakes.process import EmulatorProcess
    from hexbot.fakes.servos.faults import parse_fault

    for spec in args.fault:
        parse_fault(spec)  # a bad spec is told here, in one line, before anything starts
    emulator_args = [f"--fault={spec}" for spec in args.fault]
    if args.wire_time:
        emulator_args.append("--wire-time")
    if args.robot:
        emulator_args += ["--robot", str(args.robot)]
    if video:
        emulator_args += ["--trajectory", str(video.trajectory_path)]
    if args.mounting:
        emulator_args.append(f"--mounting={args.mounting}")
    emulator = stack.enter_context(EmulatorProcess("servos", emulator_args))
    return emulator.device


FAKE_IMU_BODY = "emulated: a scripted sway once a gait cycle, the same for every gait, not the gait's own motion"
"""What moves the fake backend's IMU; the report says so beside the stability figures."""


def _open_imu(args, stack: ExitStack):
    """The IMU measuring at --imu-rate: the emulator's on the fake backend, --imu-port's on hardware."""
    if args.backend == "hardware" and not args.imu_port:
        return None
    from hexbot.drivers.xsens import XsensMTi

    port = args.imu_port
    if args.backend == "fake":
        from hexbot.fakes.process import EmulatorProcess

        # The emulated body sways once a gait cycle (FAKE_IMU_BODY), so its variances are not noise alone.
        sway = 1.0 / 0.94
        emulator_args = ["--baudrate", str(args.imu_baudrate), "--rate", str(args.imu_rate), "--sway", f"{sway:.4f}"]
        port = stack.enter_context(EmulatorProcess("imu", emulator_args)).device
    # No main queue: the run's consumers (stability, the log) subscribe, and an unread main queue
    # would report thousands of overflowing samples that no one lost.
    imu = stack.enter_context(XsensMTi(port, args.imu_baudrate, queue_size=None))
    imu.connect(rate_hz=args.imu_rate)
    return imu


class _StabilityOverWalk:
    """Records the IMU over the gait phase only: the ramps would blur the paper's indicators.

    Called by the runtime between two ticks, so it only starts and halts the recording there;
    the indicators are computed in finish(), after the run.
    """

    def __init__(self, imu, body: str | None = None):
        from hexbot.stability import StabilityRecorder

        self.recorder = StabilityRecorder(imu)
        self.body = body  # what moves an emulated IMU, told beside its figures (None: a real IMU)
        self.result = None

    def __call__(self, phase: str) -> None:
        if phase == "gait":
            self.recorder.start()
        elif self.recorder.running:
            self.recorder.halt()

    def finish(self) -> None:
        if self.recorder.running:
            self.result = self.recorder.stop()

    def summary(self, imu) -> dict | None:
        if self.result is None:
            return None  # the run stopped before it walked
        body = {"body": self.body} if self.body else {}
        return {**self.result.to_dict(), **body, "device": imu.info.to_dict(), "link": imu.stats.to_dict()}


def _warn_latency_timer(bus) -> None:
    latency = bus.latency_timer_ms
    if latency is not None and latency > 1:
        print(f"hexbot: warning: the USB serial latency timer of {bus.port} is {latency} ms; set it "
              "to 1 ms for a fast bus (see docs/hardware.md)", file=sys.stderr)


def _summary_line(report) -> str:
    j, b = report.tick_jitter_ms, report.bus_cycle_ms
    torque = "torque off" if report.torque_off else (
        f"TORQUE NOT CONFIRMED OFF on servos {report.torque_unconfirmed}: switch the servo power off")
    faults = f", {sum(f.count for f in report.faults)} faults" if report.faults else ""
    return (f"{report.ended}: {report.ticks} ticks at {report.rate_hz:g} Hz, "
            f"{report.missed_deadlines} missed deadlines, jitter p99 {j['p99']:.3f} ms, "
            f"bus p99 {b['p99']:.3f} ms{faults}, CPU {100 * report.cpu_s / max(report.wall_s, 1e-9):.0f}%; {torque}")


def cmd_train(args) -> int:
    from hexbot.gaits.cpg_training.command import cmd_train as train  # torch: only for this command

    return train(args)


def cmd_record_ik(args) -> int:
    from hexbot.errors import HexbotError
    from hexbot.gaits.ik_dataset import record_ik
    from hexbot.robot import load_robot

    if not args.out.parent.is_dir():
        raise HexbotError(f"--out {args.out}: no such directory {args.out.parent}")
    dataset = record_ik(load_robot(args.robot))
    dataset.save(args.out)
    print(f"{args.out}: {dataset.signals.shape[0]} samples of {dataset.signals.shape[1]} joints, "
          f"{dataset.sample_dt * 1e3:g} ms apart, {dataset.samples_per_period:.1f} a gait period")
    return 0


def cmd_scan(args) -> int:
    from hexbot.drivers.dynamixel import Ax12Bus
    from hexbot.robot import load_robot

    robot = load_robot(args.robot)
    with Ax12Bus(args.port, args.baudrate) as bus:
        _warn_latency_timer(bus)
        found = bus.scan(expected=robot.servo_ids)
    rows = [{"id": s.servo_id, "model": s.model, "firmware": s.firmware,
             "joint": _joint_name(robot, s.servo_id)} for s in found]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{len(rows)} servo(s) on {args.port} at {args.baudrate} bps")
    for r in rows:
        print(f"  id {r['id']:3d}  model {r['model']:4d}  firmware {r['firmware']:3d}  {r['joint'] or '-'}")
    missing = sorted(set(robot.servo_ids) - {r["id"] for r in rows})
    if missing:
        print(f"missing from {robot.name}: " + ", ".join(robot.describe_servo(i) for i in missing))
    return 0


def _joint_name(robot, servo_id: int) -> str | None:
    try:
        return robot.joint_for_servo(servo_id).name
    except KeyError:
        return None
