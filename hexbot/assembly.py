"""Putting a run together: the one place where a robot, a gait, a backend, the IMU, the stability
recorder, the run log and the fake robot's video become one run.

A backend is where the run's devices are: `hardware` (the robot's serial ports) or `fake` (the
emulators on pseudo-terminals, in child processes). Either way the run talks to them through the
same drivers, so a backend only says which ports to open, what moves the IMU, and what it adds
around the run (the fake robot's video). A new backend is one more class in BACKENDS; nothing
else here changes.

    spec = RunSpec(gait="ik", backend="fake", duration=10)
    outcome = run(spec, warn=print)   # torque is off when this returns or raises
    print(outcome.report.summary_line())
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol

from hexbot.errors import HexbotError
from hexbot.gaits import Gait, make_gait
from hexbot.robot import Robot, load_robot
from hexbot.command import CommandSource
from hexbot.realtime import Realtime, RealtimeRequest, Scheduling
from hexbot.runtime import Clock, RunReport, TickRecord
from hexbot.telemetry.live import LiveAddress
from hexbot.vision.film import Film

if TYPE_CHECKING:
    from hexbot.sim.measured import Measure, Measured


@dataclass(frozen=True)
class RunSpec:
    """A run as the user asked for it: the options of `hexbot run`, checked by run()."""

    gait: str = "ik"
    model: Path | None = None  # --gait cpg: the TorchScript file (None: the shipped model)
    pattern: str | None = None  # --gait ik: tripod, ripple or wave (None: the gait's default, tripod)
    adaptive: bool = False  # feet that feel for the ground (ik: hexbot.gaits.adaptive, cpg: hexbot.gaits.reflex)
    backend: str = "fake"
    port: str | None = None  # the servo bus (hardware)
    robot: Path | None = None  # the robot file (None: the shipped one)
    baudrate: int | None = None  # the servo bus speed (None: the robot file's)
    duration: float | None = 10.0  # s of walking, ramps not included (None: until asked to stop)
    rate: float = 50.0  # Hz
    log: Path | None = None  # an MCAP run log
    live_view: LiveAddress | None = None  # serve the run's messages to Foxglove there (hexbot.telemetry.live)
    imu_port: str | None = None  # the MTi (hardware; the fake backend always emulates one)
    imu_baudrate: int = 115_200
    imu_rate: int = 100  # Hz
    # The fake robot's own knobs (see `hexbot emulate servos --help`).
    faults: tuple[str, ...] = ()
    wire_time: bool = False
    adapter_latency: float = 0.0  # s: the emulated USB adapter's latency timer (0: no adapter; fake only)
    mounting: str | None = None
    video: Path | None = None  # film the walk into this file afterwards (fake and sim)
    camera: Path | None = None  # the video's camera intrinsics
    # The simulated robot's own knobs (--backend sim).
    fast: bool = False  # a simulated clock: the world advances only while the loop sleeps
    seed: int = 0  # the simulated world's draw: start pose, floor friction, servo figures (and the blocks' heights)
    terrain: str = "flat"  # the simulated ground: a hexbot.sim.terrain spec (flat, blocks:H, step:H, slope:DEG, PATH.toml)
    records: Path | None = None  # keep the simulator's records (truth.csv, contacts.csv) here; default: beside the video
    # What the loop asks of the scheduler (hexbot.realtime); the emulators of fake and sim get what it got.
    realtime: RealtimeRequest = field(default_factory=RealtimeRequest)


@dataclass(frozen=True)
class Ports:
    """Where a backend's devices answer, once it has started them."""

    servos: str
    imu: str | None = None  # None: the run has no IMU
    imu_body: str | None = None  # what moves an emulated IMU, told beside its figures (None: a real IMU)
    clock: Clock | None = None  # the run's clock, if not the machine's (the simulator's stepped clock)
    # The run's clock time at which the IMU's device clock read 0, when the backend knows it (the
    # simulator's stepped MTi counts the world's time: 0.0); None for a device with a clock of its own.
    imu_zero: float | None = None
    # Seconds a servo's reply may take before the run counts it lost; None: the bus's own (4 ms, as
    # on the robot). On the stepped clock a reply late on the wall clock is the machine's hiccup,
    # not the servo's: the world stood still meanwhile.
    servo_timeout: float | None = None
    # Where the backend writes the trunk's true pose as the run goes (the simulator's truth CSV), for
    # the live view; None: the body's pose is the legs' odometry.
    truth: Path | None = None


class Backend(Protocol):
    """Where a run's devices are. Built from the spec and the robot before anything starts, the
    gait included (a bad option is a one-line HexbotError then, at once); start() brings the
    devices up for the duration of `stack`."""

    name: ClassVar[str]

    def start(self, stack: ExitStack, realtime: Realtime, gait: Gait) -> Ports:
        """Bring the devices up for `gait`; emulated ones are given `realtime`, the scheduling the run got."""
        ...

    def on_phase(self, phase: str) -> None:
        """Told "gait" and "stop" as those phases begin, between two ticks: it must return at once."""
        ...

    def after_run(self, walked: WalkTicks) -> AfterRun:
        """What the backend adds once the run is over (e.g. the video it filmed), from what the
        walk's ticks said (`walked`: how far its commands asked it to go, what a gait felt)."""
        ...

    def measured(self) -> Measured | None:
        """The trunk's motion over the last second, where the backend knows it (the simulator's
        truth), else None. Asked from the loop's thread once a second at most: it returns at once."""
        ...


@dataclass
class AfterRun:
    """What a backend adds to a run once it is over."""

    lines: list[str] = field(default_factory=list)  # for the user, e.g. the video it filmed
    film: Film | None = None  # the video of the walk, if one was filmed
    summary: dict = field(default_factory=dict)  # sections for the JSON report, e.g. the simulator's truth


class HardwareBackend:
    """The robot: its servo bus on --port, its MTi on --imu-port if given."""

    name = "hardware"

    def __init__(self, spec: RunSpec, robot: Robot):
        if not spec.port:
            raise HexbotError("--backend hardware needs --port, e.g. --port /dev/ttyUSB0")
        if spec.faults or spec.wire_time or spec.mounting or spec.adapter_latency:
            raise HexbotError("--fault, --wire-time, --adapter-latency and --mounting apply to --backend fake only")
        if spec.video or spec.camera:
            raise HexbotError("--video films the fake or simulated robot: it needs --backend fake or sim "
                              "(film a real robot with a camera and 'hexbot track')")
        _refuse_sim_options(spec, "hardware")
        self.spec = spec

    def start(self, stack: ExitStack, realtime: Realtime, gait: Gait) -> Ports:
        return Ports(self.spec.port, self.spec.imu_port)

    def on_phase(self, phase: str) -> None:
        pass

    def after_run(self, walked: WalkTicks) -> AfterRun:
        return AfterRun()

    def measured(self) -> None:
        return None  # the robot's own motion is measured by a camera afterwards ('hexbot track'), not live


def _check_emulated(spec: RunSpec) -> None:
    """What a backend of emulated devices (fake, sim) refuses before anything starts, in one line."""
    if spec.port or spec.imu_port:
        raise HexbotError("--port and --imu-port name the real robot's devices: they need --backend hardware")
    from hexbot.fakes.servos.faults import parse_fault

    for fault in spec.faults:
        parse_fault(fault)


def _refuse_sim_options(spec: RunSpec, backend: str) -> None:
    if spec.fast or spec.seed or spec.terrain != "flat":
        raise HexbotError(f"--fast, --seed and --terrain drive the simulated robot: they need --backend sim, "
                          f"not {backend}")


FAKE_IMU_BODY = "emulated: a scripted sway once a gait cycle, the same for every gait, not the gait's own motion"
"""What moves the fake backend's IMU; the report says so beside the stability figures."""


class FakeBackend:
    """The built-in fake robot: a servo emulator and an MTi emulator in child processes, each on a
    pseudo-terminal (hexbot.fakes). Their processes end with the run, however it ends."""

    name = "fake"

    def __init__(self, spec: RunSpec, robot: Robot):
        _check_emulated(spec)
        _refuse_sim_options(spec, "fake")
        self.spec = spec
        self.video = None
        if spec.video or spec.camera:
            from hexbot.fakes.run_video import RunVideo

            self.video = RunVideo.prepare(spec.video, spec.camera)

    def start(self, stack: ExitStack, realtime: Realtime, gait: Gait) -> Ports:
        from hexbot.drivers.dynamixel import REPLY_TIMEOUT
        from hexbot.fakes.process import EmulatorProcess

        spec = self.spec
        servo_args = [f"--fault={fault}" for fault in spec.faults] + realtime.emulator_args()
        if spec.wire_time:
            servo_args.append("--wire-time")
        if spec.adapter_latency:
            servo_args.append(f"--adapter-latency={1e3 * spec.adapter_latency:g}")
        if spec.robot:
            servo_args += ["--robot", str(spec.robot)]
        if self.video:
            servo_args += ["--trajectory", str(self.video.trajectory_path)]
        if spec.mounting:
            servo_args.append(f"--mounting={spec.mounting}")
        servos = stack.enter_context(EmulatorProcess("servos", servo_args))
        # The emulated body sways once a gait cycle (FAKE_IMU_BODY), so its variances are not noise alone.
        imu_args = ["--baudrate", str(spec.imu_baudrate), "--rate", str(spec.imu_rate),
                    "--sway", f"{1.0 / gait.period:.4f}", *realtime.emulator_args()]
        imu = stack.enter_context(EmulatorProcess("imu", imu_args))
        # A reply held by the emulated adapter is late by up to its latency timer, as on the robot,
        # where the bus reads the timer from Linux and waits that long on top of its own timeout;
        # a pseudo-terminal has no timer to read, so the emulated one is told.
        timeout = REPLY_TIMEOUT + spec.adapter_latency if spec.adapter_latency else None
        return Ports(servos.device, imu.device, FAKE_IMU_BODY, servo_timeout=timeout)

    def on_phase(self, phase: str) -> None:
        if self.video:
            self.video(phase)

    def after_run(self, walked: WalkTicks) -> AfterRun:
        # After the run: the emulator has written the whole trajectory by now.
        if not self.video:
            return AfterRun()
        film, lines = self.video.render()
        return AfterRun(lines, film)

    def measured(self) -> None:
        return None  # the fake robot's body is a scripted sway, not a walk: nothing to measure


SIM_IMU_BODY = "simulated: the MuJoCo trunk's own motion, with the MTi-30's noise figures"
STEPPED_SERVO_TIMEOUT = 0.05  # s of wall time a stepped simulator's servo may take to answer (Ports.servo_timeout)


class SimBackend:
    """The simulated robot (hexbot.sim, the sim extra): a MuJoCo world in a child process that
    serves the servo bus and the MTi on two ptys, in real time or, with --fast, stepped by the
    run's own clock (hexbot.sim.clock), on the spec's terrain (hexbot.sim.terrain). After the run
    it tells the simulator's truth of the walk, over the course, and, with --video, renders the walk
    from the states it recorded."""

    name = "sim"

    def __init__(self, spec: RunSpec, robot: Robot):
        from hexbot.sim import import_mujoco
        from hexbot.sim.terrain import parse_terrain

        _check_emulated(spec)
        if spec.adapter_latency:
            raise HexbotError("--adapter-latency emulates a USB adapter before the fake robot's servos: "
                              "it needs --backend fake")
        import_mujoco()  # a missing sim extra is one line, before anything starts
        if robot.mass is None:
            raise HexbotError(f"{robot.source}: --backend sim needs the robot's masses: add a [mass] section "
                              "(see calibration/phantomx.toml)")
        self.spec, self.robot = spec, robot
        self.terrain = parse_terrain(spec.terrain, spec.seed)  # a bad spec or course file is one line, now
        self.video = None
        if spec.video or spec.camera:
            from hexbot.sim.run_video import SimVideo

            self.video = SimVideo.prepare(spec.video, spec.camera)
        self.records: Path | None = None  # made as the simulator starts
        self.clock = None
        self.walk: dict[str, float] = {}
        self._truth_tail = None  # the trunk's recent motion, once the simulator writes its truth

    def start(self, stack: ExitStack, realtime: Realtime, gait: Gait) -> Ports:
        import tempfile
        import time

        from hexbot.fakes.process import EmulatorProcess
        from hexbot.sim.measured import TruthTail

        spec = self.spec
        # The simulator's records: where the spec says, else beside the video when there is one
        # (the user may want the truth), else in a directory of the run's own, until after_run.
        if spec.records or self.video:
            self.records = spec.records or self.video.path.with_name(self.video.path.name + ".sim")
            self.records.mkdir(parents=True, exist_ok=True)
        else:
            self._tmp = tempfile.TemporaryDirectory(prefix="hexbot-sim-")
            self.records = Path(self._tmp.name)
        args = ["--seed", str(spec.seed), "--terrain", spec.terrain, "--record", str(self.records),
                "--imu-baudrate", str(spec.imu_baudrate), "--imu-rate", str(spec.imu_rate), *realtime.emulator_args()]
        args += [f"--fault={fault}" for fault in spec.faults]
        args += ["--wire-time"] if spec.wire_time else []
        args += [f"--mounting={spec.mounting}"] if spec.mounting else []
        args += ["--robot", str(spec.robot)] if spec.robot else []
        pass_fds = ()
        if spec.fast:
            import socket

            from hexbot.sim.clock import SteppedClock

            ours, theirs = socket.socketpair()
            args += ["--clock-fd", str(theirs.fileno())]
            pass_fds = (theirs.fileno(),)
        try:
            simulator = stack.enter_context(EmulatorProcess("sim", args, start_timeout=60.0, devices=2,
                                                            pass_fds=pass_fds))
        finally:
            if spec.fast:
                theirs.close()  # the child holds its own copy
        if spec.fast:
            self.clock = SteppedClock(ours)
            stack.callback(ours.close)  # before the simulator is stopped: its stepping thread sees the end
        servos, imu = simulator.devices
        # On the clock the simulator stamps its truth with, like on_phase's.
        self._truth_tail = TruthTail(self.records / "truth.csv", now=self.clock.now if self.clock else time.monotonic)
        # Stepped, the MTi emulator's clock is the world's (its SampleTimeFine starts at 0 with the world).
        stepped = self.clock is not None
        return Ports(servos, imu, SIM_IMU_BODY, clock=self.clock, imu_zero=0.0 if stepped else None,
                     servo_timeout=STEPPED_SERVO_TIMEOUT if stepped else None, truth=self.records / "truth.csv")

    def on_phase(self, phase: str) -> None:
        # On the clock the simulator stamps its records with: the stepped clock, or the wall's.
        import time

        now = self.clock.now() if self.clock else time.monotonic()
        if phase == "gait":
            self.walk["start"] = now
        elif phase == "stop" and "start" in self.walk:
            self.walk["end"] = now

    def measured(self) -> Measured | None:
        # The tail of the truth CSV, read at most once a second (TruthTail): a few kB, well under a ms.
        return self._truth_tail() if self._truth_tail is not None else None

    def after_run(self, walked: WalkTicks) -> AfterRun:
        import json

        from hexbot.sim.recording import read_truth_rows, walk_truth

        world = json.loads((self.records / "world.json").read_text())
        clock = ("simulated (--fast): the world advanced only while the loop slept, so missed deadlines, jitter "
                 "and bus times are not measured" if self.spec.fast else "real time")
        section = {"body": "simulated (MuJoCo)", "clock": clock, "seed": world["seed"], "params": world["params"],
                   "terrain": world["terrain"]}
        if "end" not in self.walk:
            return AfterRun(["simulator truth: the run stopped before it walked"], summary={"sim": section})
        truth = walk_truth(read_truth_rows(self.records / "truth.csv"), self.walk["start"], self.walk["end"],
                           self.terrain, walked.commanded_m)
        section["truth"] = truth.to_dict()
        lines = [truth.line()]
        if walked.felt:  # a gait that felt the ground: judged against the feet's true contacts
            from hexbot.sim.contact_truth import judge_contacts
            from hexbot.sim.recording import read_contacts

            true_t, true_down, _ = read_contacts(self.records / "contacts.csv")
            figures = judge_contacts(true_t, true_down, walked.felt_at, walked.felt, 1.0 / self.spec.rate,
                                     self.walk["start"], self.walk["end"])
            section["contact"] = figures.to_dict()
            lines.append(figures.line())
        section["walk"] = dict(self.walk)  # on the clock of the simulator's records (records: where they are)
        section["records"] = str(self.records) if self.video else None
        if self.spec.fast:
            factor = self.clock.real_time_factor()
            section["real_time_factor"] = round(factor, 2) if factor else None
            pace = f", {factor:.1f}x real time" if factor else ""
            lines.append(f"clock: simulated (--fast){pace}; missed deadlines, jitter and bus times are not measured")
        film = None
        if self.video:
            film, film_lines = self.video.render(self.robot, self.spec.seed, self.terrain, self.records, self.walk)
            lines += film_lines
        return AfterRun(lines, film, {"sim": section})


BACKENDS: dict[str, Callable[[RunSpec, Robot], Backend]] = {
    backend.name: backend for backend in (FakeBackend, HardwareBackend, SimBackend)
}


@dataclass
class RunOutcome:
    """What a run did: its report, the JSON summary (`--report`), and what to tell the user."""

    report: RunReport
    summary: dict
    lines: list[str] = field(default_factory=list)  # e.g. the video filmed after the run
    warnings: list[str] = field(default_factory=list)  # e.g. a log that could not keep up
    film: Film | None = None  # the walk's video (--video)

    def save_report(self, path: Path) -> None:
        """The JSON report (`hexbot run --report`)."""
        import json

        path.write_text(json.dumps(self.summary, indent=2) + "\n")


def run(spec: RunSpec, warn: Callable[[str], None], on_phase: Callable[[str], None] | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        commands: Callable[[Gait], CommandSource] | None = None,
        status: Callable[[Measure], Callable[[TickRecord], None]] | None = None,
        gait: Callable[[Robot], Gait] | None = None) -> RunOutcome:
    """Check the spec, start the backend, run the gait with Ctrl-C and SIGTERM stopping it safely.

    Every option a user can get wrong is refused before anything starts (one-line HexbotError);
    torque is off when this returns or raises. `warn` hears what the user should know at once
    (a slow USB adapter). `on_phase`, if given, is told "gait" and "stop" as those phases begin,
    between two ticks, like a backend's (it must return at once): e.g. a live camera that
    measures the walk only. `on_tick` hears every tick's record after the log (it must return
    at once too): e.g. a status line. `commands` makes the run's command source from the gait
    (it may refuse the gait with a HexbotError); a source that is a context manager is entered
    for the run and left however it ends (a socket closed, a terminal restored). Without it the
    gait walks its default command. `status`, if given, makes a live status line from the backend's
    measure of the walk (Backend.measured; hexbot.cli.status.status_for): it hears every tick after
    `on_tick`, and one that is a context manager is left as the run ends, before its devices close.
    `gait`, if given, makes the gait from the robot instead of spec.gait (the contact calibration's).
    """
    from hexbot.drivers.dynamixel import Ax12Bus
    from hexbot.hardware.ax12_joints import Ax12Joints
    from hexbot.runtime import Runtime, RuntimeConfig, stop_on_signals

    robot = load_robot(spec.robot)
    if spec.model and spec.gait != "cpg":
        raise HexbotError("--model applies to --gait cpg only")
    if spec.pattern and spec.gait != "ik":
        raise HexbotError("--pattern applies to --gait ik only")
    if spec.backend not in BACKENDS:
        raise HexbotError(f"unknown backend {spec.backend!r}; choose one of: {', '.join(BACKENDS)}")
    if spec.live_view:
        from hexbot.telemetry.live import require_foxglove

        require_foxglove()
    backend = BACKENDS[spec.backend](spec, robot)  # before the gait, which takes a while to make
    settings = {"model": spec.model} if spec.model else ({"pattern": spec.pattern} if spec.pattern else {})
    if spec.adaptive:
        settings["adaptive"] = True
    gait = gait(robot) if gait is not None else make_gait(spec.gait, robot, **settings)
    scheduling = _scheduling(spec, warn)

    with ExitStack() as stack:
        # Entered first, left last: the loop keeps its priority until its devices have stopped.
        stack.enter_context(scheduling)
        source = commands(gait) if commands else None
        if hasattr(source, "__enter__"):
            source = stack.enter_context(source)
        ports = backend.start(stack, scheduling.got, gait)
        timeout = {"timeout": ports.servo_timeout} if ports.servo_timeout else {}
        bus = stack.enter_context(Ax12Bus(ports.servos, spec.baudrate or robot.baudrate, names=robot.servo_names,
                                          **timeout))
        slow = slow_adapter_warning(bus)
        if slow:
            warn(slow)
        imu = _open_imu(ports.imu, spec, robot, stack) if ports.imu else None
        scheduling.lift_port_workers([ports.servos, ports.imu])
        for line in imu.config.warnings if imu else ():  # what the MTi applied differently: a lowered rate, say
            warn(f"{ports.imu}: {line}")
        device_time = None
        if ports.clock is not None and ports.imu_zero is not None:
            device_time = lambda: ports.clock.now() - ports.imu_zero  # noqa: E731
        stability = StabilityOverWalk(imu, ports.imu_body, device_time) if imu else None
        log = _open_log(spec, robot, gait, ports, imu, stack) if spec.log or spec.live_view else None
        listeners = [listener for listener in (stability, backend.on_phase, on_phase) if listener is not None]

        def tell_phase(phase: str) -> None:
            for listener in listeners:
                listener(phase)

        line = status(backend.measured) if status else None
        if hasattr(line, "__enter__"):
            line = stack.enter_context(line)  # left first as the run ends: the line's newline before anything else
        walked = WalkTicks()
        tick_listeners = [listener for listener in (walked, log.put if log else None, on_tick, line)
                          if listener is not None]

        def tell_tick(record: TickRecord) -> None:
            for listener in tick_listeners:
                listener(record)

        runtime = Runtime(robot, gait, Ax12Joints(robot, bus), RuntimeConfig(rate=spec.rate), clock=ports.clock,
                          on_phase=tell_phase, on_tick=tell_tick, warn=warn,
                          commands=source)
        scheduling.arrange_threads()  # every helper of the run has started by now; none starts later
        with stop_on_signals(runtime):
            report = runtime.run(spec.duration, gait_name=spec.gait)
        report.realtime = scheduling.got
        if stability:
            stability.finish()

    summary = report.to_dict()
    summary.update(backend=spec.backend, port=ports.servos, robot=robot.source, bus=asdict(bus.stats))
    if stability:
        summary["imu"] = stability.summary()
    after = backend.after_run(walked)  # before the log closes: what it adds (the simulator's truth) is logged too
    summary.update(after.summary)
    outcome = RunOutcome(report, summary, after.lines, film=after.film)
    if log:
        log.close(summary)
        if log.stats.error or log.stats.dropped:
            outcome.warnings.append(f"{log.name} is incomplete: "
                                    f"{log.stats.error or f'{log.stats.dropped} records dropped'}")
    return outcome


class WalkTicks:
    """What the walk's ticks said, for a backend to judge after the run: a tick listener.

    `commanded_m`: how far forward the walk's commands asked the robot to go (m), each gait tick's
    commanded forward speed (TickRecord.drive.vx, the robot's frame) summed over the time since the
    gait tick before it. Every gait tick carries the command it followed, the gait's default when
    the run has no command source, so this is the integral of the commanded speed over the walk.
    `felt`: a feeling gait's reads of each gait tick (TickRecord.contacts) with the tick's due time
    on the run's clock (`felt_at`), empty for a gait that feels nothing.
    """

    def __init__(self):
        self.commanded_m = 0.0
        self.felt_at: list[float] = []
        self.felt: list[tuple[bool | None, ...]] = []
        self._last: float | None = None  # the previous gait tick's time

    def __call__(self, record: TickRecord) -> None:
        if record.drive is None or record.command is None:
            return  # a ramp's tick, or the wake-up that ended the walk
        if self._last is not None:
            self.commanded_m += record.drive.vx * (record.time - self._last)
        self._last = record.time
        if record.contacts is not None:
            self.felt_at.append(record.deadline)
            self.felt.append(record.contacts)


STEPPED_NOT_REALTIME = "not asked for: on a simulated clock (--fast) there are no deadlines to keep"


def _scheduling(spec: RunSpec, warn: Callable[[str], None]) -> Scheduling:
    """What the run asks of the scheduler: its --realtime, or nothing on a simulated clock, where
    --realtime require is a mistake to tell."""
    if not spec.fast:
        return Scheduling(spec.realtime, warn)
    if spec.realtime.mode == "require":
        raise HexbotError("--realtime require: a run on the simulated clock (--fast) has no deadlines to keep; "
                          "leave out --fast, or --realtime")
    return Scheduling(RealtimeRequest("off"), warn, why_off=STEPPED_NOT_REALTIME)


def slow_adapter_warning(bus) -> str | None:
    """What to tell a user whose USB serial adapter holds every reply for more than 1 ms, or None."""
    latency = bus.latency_timer_ms
    if latency is None or latency <= 1:
        return None
    return (f"the USB serial latency timer of {bus.port} is {latency} ms; set it to 1 ms for a fast bus "
            "(tools/install_udev_rule.sh, docs/hardware.md)")


def _open_imu(port: str, spec: RunSpec, robot: Robot, stack: ExitStack):
    """The MTi on `port`, measuring at the spec's rate, its samples in the body frame (the robot
    file's [imu] mounting)."""
    from hexbot.drivers.xsens import XsensMTi

    # No main queue: the run's consumers (stability, the log) subscribe, and an unread main queue
    # would report thousands of overflowing samples that no one lost.
    imu = stack.enter_context(XsensMTi(port, spec.imu_baudrate, queue_size=None, mount=robot.imu))
    imu.connect(rate_hz=spec.imu_rate)
    return imu


def _open_log(spec: RunSpec, robot: Robot, gait: Gait, ports: Ports, imu, stack: ExitStack):
    """The run's MCAP log and live view (hexbot.telemetry) on the run's clock; run() closes it with the
    run's summary. The body's pose on /tf: the simulator's truth where the backend writes it, else
    the legs' odometry over the joints' present angles."""
    from hexbot.telemetry.writer import open_run_log

    if ports.truth is not None:
        from hexbot.sim.measured import TruthPose

        body = TruthPose(ports.truth)
    else:
        from hexbot.fakes.body import LegOdometry

        body = LegOdometry(robot)
    log = open_run_log(spec.log, robot, spec.gait, gait, spec.model, clock_now=ports.clock.now() if ports.clock else None,
                       imu_zero=ports.imu_zero, live=spec.live_view, body=body, rate_hz=spec.rate,
                       duration_s=spec.duration, backend=spec.backend, port=ports.servos)
    # A run ended by an exception still leaves a closed, indexed log (without a run report).
    stack.push(lambda exc_type, *_: log.close() if exc_type else None)
    if imu:
        log.follow_imu(imu)
    return log


class StabilityOverWalk:
    """Records the IMU over the gait phase only: the ramps would blur the paper's indicators.

    Called by the runtime between two ticks, so it only starts and halts the recording there;
    the indicators are computed in finish(), after the run.
    """

    def __init__(self, imu, body: str | None = None, device_time: Callable[[], float] | None = None):
        from hexbot.imu.stability import StabilityRecorder

        self.imu = imu
        self.recorder = StabilityRecorder(imu)
        self.recorder.prepare()  # its thread started now, not by the loop as the walk begins
        self.body = body  # what moves an emulated IMU, told beside its figures (None: a real IMU)
        # The MTi's own time read off the run's clock, where the backend knows how (the simulator's
        # stepped MTi counts the world's time). With it the walk's samples are chosen by their
        # device time, not by when they arrived, so a stepped run keeps exactly the same samples.
        self.device_time = device_time
        self.window: list[float] = []
        self.result = None

    def __call__(self, phase: str) -> None:
        if phase == "gait":
            self.recorder.start()
        if self.device_time is not None:
            self.window.append(self.device_time())
        elif phase != "gait" and self.recorder.running:
            self.recorder.halt()

    def finish(self) -> None:
        if not self.recorder.running:
            self.recorder.close()
            return
        if self.device_time is None:
            self.result = self.recorder.stop()
            return
        # The walk's (gait, stop); a walk ended by a bus failure has no stop phase: it ended now.
        start, end = self.window[0], self.window[1] if len(self.window) > 1 else self.device_time()
        self.recorder.wait_for_time(end, timeout=2.0)  # the walk's last samples, still on the way
        self.result = self.recorder.stop(window=(start, end))

    def summary(self) -> dict | None:
        """The report's `imu` section; None when the run stopped before it walked."""
        if self.result is None:
            return None
        body = {"body": self.body} if self.body else {}
        return {**self.result.to_dict(), **body, "device": self.imu.info.to_dict(), "link": self.imu.stats.to_dict()}
