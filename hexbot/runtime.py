"""The gait runtime: a fixed-rate loop that takes a gait to the servos, safely.

Each tick: command source -> the command in force -> gait step -> joint targets -> safety (clamp to limits, cap joint speed) -> the hardware
boundary (hexbot.hardware: one cycle() sends every goal and returns the feedback read this tick,
as many reads as fit the bus's share of the period: `bus_share` of it, less the tick's own work
as measured).
The runtime speaks joint angles and SI units only; what a servo register or a serial port is, the
hardware implementation knows.

A run has three phases. start: read the present pose, time the feedback reads (servos that
cannot be read within the silence bound stop the run here, before any torque), enable torque,
ramp to the gait's first pose. gait: step the gait under the source's commands for the requested
duration (or until asked to stop, with no duration). stop: ramp to the
rest pose (sitting on the belly), then disable torque. A stop request (Ctrl-C, SIGTERM) or a
persistent servo fault ends the start or gait phase early; the stop phase always runs, and torque
is disabled on every exit path.
"""

from __future__ import annotations

import gc
import math
import resource
import signal
import sys
import time
import traceback
from collections import Counter
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Iterator, Protocol, Sequence

import numpy as np

from hexbot.command import Command, CommandSource, Constant, EndOfCommands
from hexbot.errors import STOP_SIGNALS, HexbotError, StopSignal
from hexbot.gaits import FeelingGait, Gait
from hexbot.hardware import BusBudget, DurationEstimate, Hardware, JointRead
from hexbot.realtime import Realtime
from hexbot.robot import Robot
from hexbot.safety import SafetyFilter


class Clock(Protocol):
    """Where the loop gets its time; injected so the timing logic is testable."""

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...


class MonotonicClock:
    """The system's monotonic clock (perf_counter: CLOCK_MONOTONIC, sub-microsecond resolution)."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.perf_counter()
        if remaining > 0:
            time.sleep(remaining)


class RateLoop:
    """Deadlines at t0 + k * period, so the loop never drifts however long a tick takes.

    A tick that overruns makes the loop skip the deadlines already past (counted as missed) and
    wait for the next one: the schedule stays on its grid instead of bunching ticks together.
    """

    def __init__(self, period: float, clock: Clock):
        self.period = period
        self.clock = clock
        self.t0 = clock.now()
        self.k = 0
        self.missed = 0
        self.jitter: list[float] = []  # wake-up time minus deadline, s

    def wait(self) -> float:
        """Sleep until the next deadline; return the time since start that the tick stands for."""
        self.k += 1
        late = math.floor((self.clock.now() - self.t0) / self.period) - self.k + 1
        if late > 0:
            self.missed += late
            self.k += late
        deadline = self.t0 + self.k * self.period
        self.clock.sleep_until(deadline)
        self.jitter.append(self.clock.now() - deadline)
        return self.k * self.period


@dataclass(frozen=True)
class TickRecord:
    """One wake-up of the loop, as told to a tick observer (e.g. the telemetry log).

    `command` is None when the phase had ended at this wake-up: nothing was sent, but the
    wake-up still counts in the loop's jitter. Times are the runtime clock's, in seconds.
    """

    phase: str  # "start", "gait" or "stop"
    index: int  # deadline number since the loop started
    time: float  # the tick's time since the loop started (index / rate)
    deadline: float  # clock time the tick was due
    jitter: float  # wake-up minus deadline
    missed: int  # deadlines skipped just before this one (the previous tick overran)
    command: np.ndarray | None = None  # joint goals sent, rad, canonical order (after safety)
    clamped: bool = False  # the safety filter changed the target
    bus: float = 0.0  # time spent writing goals and reading feedback
    reads: tuple[JointRead, ...] = ()
    drive: Command | None = None  # the walking command the gait followed this tick (None in the ramps)
    contacts: tuple[bool | None, ...] | None = None  # a feeling gait's feet, as this tick's reads felt them (FeelingGait.felt)


GIL_SWITCH_INTERVAL = 0.0005  # s, while a run is on; see Runtime.run


@dataclass(frozen=True)
class RuntimeConfig:
    """How the loop runs; the defaults suit an AX-12A hexapod at 50 Hz."""

    rate: float = 50.0  # Hz
    silence_timeout: float = 0.5  # s without a clean reply from a servo before the run stops
    ramp_speed: float = 1.0  # rad/s of the largest joint move in the start and stop ramps
    min_ramp: float = 1.0  # s, the shortest start or stop ramp
    # The share of the period a tick may spend on its own work and the bus together; the rest is
    # the margin for a late wake-up, a read slower than its estimate and one lost reply (the bus
    # waits 4 ms for it, plus an adapter's latency). The bus gets what the tick's own work (gait,
    # safety, observers), as measured, leaves of it.
    bus_share: float = 0.5
    # Each servo is read at least this many times within the silence timeout, however a tick's
    # reads are timed (a read the budget would leave out is made anyway): it takes that many
    # lost replies in a row to stop a run, not a few reads made slow by a loaded computer.
    # 8 at 50 Hz and 0.5 s is 6 reads a tick for 18 servos. A bus too slow for it makes what
    # fits (one at least), and the start says what that leaves of the bound.
    reads_per_silence: int = 8


def ramp(start: np.ndarray, end: np.ndarray, config: RuntimeConfig) -> Callable[[float], np.ndarray | None]:
    """The start and stop ramps: a smooth (cosine) move from start to end, at least min_ramp long,
    gentle on big moves; the joint angles at tau s into it, None once it is over."""
    length = max(config.min_ramp, float(np.max(np.abs(end - start))) / config.ramp_speed)

    def motion(tau: float) -> np.ndarray | None:
        if tau > length + 1e-9:
            return None
        return start + (end - start) * (0.5 - 0.5 * math.cos(math.pi * tau / length))

    return motion


@dataclass
class FaultRecord:
    """One kind of fault seen on one servo during a run."""

    servo: int
    joint: str
    kind: str  # "silent", "corrupt", or an alarm bit name such as "overload"
    count: int = 0
    first_s: float = 0.0


@dataclass(frozen=True)
class FeedbackAge:
    """How old one servo's last good reading was at the end of each tick (s): when it was read
    that tick, 0; the oldest reading the silence bound is measured against."""

    servo: int
    joint: str
    p50_s: float
    p99_s: float


@dataclass
class RunReport:
    """What a run did, for the JSON report and the one-line summary."""

    gait: str
    rate_hz: float
    duration_s: float | None  # None: walk until asked to stop (`hexbot drive`)
    ticks: int = 0  # gait-phase ticks
    start_ticks: int = 0
    stop_ticks: int = 0
    missed_deadlines: int = 0
    tick_jitter_ms: dict[str, float] = field(default_factory=lambda: percentiles_ms([]))  # zeros until it ticks
    bus_cycle_ms: dict[str, float] = field(default_factory=lambda: percentiles_ms([]))
    clamped_ticks: int = 0
    reads_per_s: float = 0.0  # feedback reads attempted per second of driven ticks
    least_reads: int = 0  # the reads every tick makes whatever they cost, planned at start (0: not yet)
    feedback_age: list[FeedbackAge] = field(default_factory=list)  # each servo's, canonical order
    warnings: list[str] = field(default_factory=list)  # said at start, before torque came on
    faults: list[FaultRecord] = field(default_factory=list)
    max_temperature_c: float | None = None  # hottest servo seen in the feedback reads
    min_voltage_v: float | None = None  # lowest supply voltage seen
    ended: str = "not started"  # "completed", or why the run stopped early
    failed: bool = False  # it stopped on a fault or a bus error, not on request or completion
    torque_off: bool = False
    torque_unconfirmed: list[int] = field(default_factory=list)
    sat_down: bool = False  # the stop ramp ran to the rest pose (False: not started, or the bus failed in it)
    traceback: str | None = None  # an error that was a bug in hexbot (not a HexbotError): where it was raised
    realtime: Realtime | None = None  # the scheduling the loop ran with (hexbot.realtime), when the run asked
    wall_s: float = 0.0  # the whole run, ramps and torque off included
    cpu_s: float = 0.0  # CPU time of this process (the fake backend's emulator not included)
    peak_rss_mb: float = 0.0

    def __post_init__(self):
        # Rebuilt from its JSON (hexbot report), the records come back as dicts.
        self.feedback_age = [FeedbackAge(**age) if isinstance(age, dict) else age for age in self.feedback_age]
        if isinstance(self.realtime, dict):
            self.realtime = Realtime.from_dict(self.realtime)

    def to_dict(self) -> dict:
        return asdict(self)

    def summary_line(self, end_known: bool = True) -> str:
        """The line `hexbot run` prints, and `hexbot report` prints again from the run's log.

        A log cut short holds the ticks but not the run's end: with `end_known` False the CPU
        time and torque off, which only the end tells, are said to be missing instead.
        """
        j, b = self.tick_jitter_ms, self.bus_cycle_ms
        faults = f", {sum(f.count for f in self.faults)} faults" if self.faults else ""
        reads = ""
        if self.feedback_age:  # the oldest servo's: the one the silence bound is closest to
            oldest = max(age.p99_s for age in self.feedback_age)
            reads = f", {self.reads_per_s:.0f} reads/s, feedback age p99 {oldest:.3f} s"
        scheduling = f", {self.realtime.word()}" if self.realtime is not None else ""
        line = (f"{self.ended}: {self.ticks} ticks at {self.rate_hz:g} Hz{scheduling}, {self.missed_deadlines} missed deadlines, "
                f"jitter p99 {j['p99']:.3f} ms, bus p99 {b['p99']:.3f} ms{reads}{faults}")
        if not end_known:
            return f"{line}; CPU time and torque off: not in the log"
        torque = "torque off" if self.torque_off else (
            f"TORQUE NOT CONFIRMED OFF on servos {self.torque_unconfirmed}: switch the servo power off")
        return f"{line}, CPU {100 * self.cpu_s / max(self.wall_s, 1e-9):.0f}%; {torque}"


def percentiles_ms(samples: Sequence[float]) -> dict[str, float]:
    """p50, p99 and max of durations in seconds, in milliseconds."""
    if not samples:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    ms = np.asarray(samples) * 1e3
    return {"p50": round(float(np.percentile(ms, 50)), 4),
            "p99": round(float(np.percentile(ms, 99)), 4),
            "max": round(float(ms.max()), 4)}


class ServoHealth:
    """Tracks when each servo last gave a clean reply, and the faults seen.

    One rule covers silence and alarms alike: a servo that has not answered cleanly (answered,
    with no alarm bit such as overload or overheating) for longer than the bound is a persistent
    fault, and the run stops.
    """

    def __init__(self, robot: Robot, bound: float, now: float):
        self.robot = robot
        self.bound = bound
        self.last_clean = {sid: now for sid in robot.servo_ids}
        self.last_kind: dict[int, str] = {}
        self.records: dict[tuple[int, str], FaultRecord] = {}
        self.max_temperature: float | None = None
        self.min_voltage: float | None = None
        self._column = {sid: i for i, sid in enumerate(robot.servo_ids)}
        self.last_good = np.full(len(self._column), now)  # clock time of each servo's last reading
        self.ages: list[np.ndarray] = []  # one row a tick: now - last_good, canonical servo order
        self.reads = 0

    def tick_done(self, now: float) -> None:
        """A tick has taken its reads: note how old each servo's latest reading is now."""
        self.ages.append(now - self.last_good)

    def feedback_age(self) -> list[FeedbackAge]:
        """p50 and p99 of each servo's feedback age over the ticks, canonical order."""
        if not self.ages:
            return []
        p50, p99 = np.percentile(np.array(self.ages), [50, 99], axis=0)
        return [FeedbackAge(sid, self.robot.joint_for_servo(sid).name, round(float(p50[i]), 4),
                            round(float(p99[i]), 4)) for sid, i in self._column.items()]

    def record(self, servo_id: int, kind: str, t: float) -> None:
        key = (servo_id, kind)
        if key not in self.records:
            joint = self.robot.joint_for_servo(servo_id).name
            self.records[key] = FaultRecord(servo_id, joint, kind, first_s=round(t, 3))
        self.records[key].count += 1
        self.last_kind[servo_id] = kind

    def observe(self, read: JointRead, t: float, now: float) -> None:
        self.reads += 1
        if read.feedback is None:
            self.record(read.servo_id, read.failure, t)
            return
        now = read.asked_at if read.asked_at is not None else now  # a split read's reading is as old as its asking
        self.last_good[self._column[read.servo_id]] = now
        feedback, first = read.feedback, self.max_temperature is None
        self.max_temperature = feedback.temperature if first else max(self.max_temperature, feedback.temperature)
        self.min_voltage = feedback.voltage if first else min(self.min_voltage, feedback.voltage)
        alarms = read.alarms  # filtered from the flags on each access: once a read, on the 50 Hz path
        for alarm in alarms:
            self.record(read.servo_id, alarm, t)
        if not alarms:
            self.last_clean[read.servo_id] = now

    def persistent_fault(self, now: float) -> str | None:
        """A one-line reason to stop, or None while every servo is healthy."""
        for servo_id, last in self.last_clean.items():
            if now - last > self.bound:
                kind = self.last_kind.get(servo_id, "silent")
                what = {"silent": "silent", "corrupt": "answering with corrupt packets"}.get(
                    kind, f"reporting {kind}")
                return f"{self.robot.describe_servo(servo_id)} {what} for more than {self.bound:g} s"
        return None


class Runtime:
    """Runs a gait on the hardware once: safe start, fixed-rate gait loop, safe stop. See the module doc."""

    def __init__(self, robot: Robot, gait: Gait, hardware: Hardware, config: RuntimeConfig = RuntimeConfig(),
                 clock: Clock | None = None, rest_pose: np.ndarray | None = None,
                 on_phase: Callable[[str], None] | None = None,
                 on_tick: Callable[[TickRecord], None] | None = None,
                 warn: Callable[[str], None] | None = None, commands: CommandSource | None = None):
        self.robot = robot
        self.gait = gait
        self._feeling = gait if isinstance(gait, FeelingGait) else None  # told the reads of every walking tick
        # Asked once a gait tick for the command in force; without one the gait walks its default.
        self.commands = commands if commands is not None else Constant(gait.default_command)
        self.drive: Command | None = None  # the command the current tick follows
        self.hardware = hardware
        self.config = config
        self.clock = clock or MonotonicClock()
        self.period = 1.0 / config.rate
        self.rest_pose = rest_pose
        self.on_phase = on_phase  # told "gait" and "stop" as those phases begin (e.g. to record the IMU)
        # Called with every wake-up's TickRecord, after the tick's bus work: it must return at
        # once (the telemetry log batches records and never waits on its pipe).
        self.on_tick = on_tick
        self.warn = warn  # hears, at start, what the user should change (e.g. a slow adapter)
        self.work_time = DurationEstimate()  # a tick's own work besides the bus, on self.clock
        self._least_reads = 1  # reads a tick makes whatever they cost, planned at start (_plan_reads)
        self.stop_reason: str | None = None
        self.stopped_on_fault = False
        self.listener_error: str | None = None  # a listener's traceback, dropped in the stop phase
        self.safety = SafetyFilter.for_robot(robot, self.period)
        self.bus_times: list[float] = []

    def request_stop(self, reason: str, fault: bool = False) -> None:
        """Ask the run to end: the current phase ends at the next tick and the robot sits down."""
        if self.stop_reason is None:
            self.stop_reason = reason
            self.stopped_on_fault = fault

    def run(self, duration: float | None, gait_name: str = "") -> RunReport:
        """Start, walk for `duration` seconds (None: until a stop is requested), stop; torque is off
        when this returns or raises.

        A robot that cannot be started (a servo missing) raises HexbotError before any torque is
        enabled; a bus failure during the run ends it early and is told in `report.ended`.
        """
        report = RunReport(gait=gait_name, rate_hz=self.config.rate, duration_s=duration)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        present = self.hardware.read_pose()
        report.warnings = self._plan_reads()
        report.least_reads = self._least_reads
        for warning in report.warnings:
            if self.warn is not None:
                self.warn(warning)
        # Reader threads share this process (the IMU's): when the loop wakes, it would wait up
        # to the interpreter's switch interval (5 ms) for the GIL. 0.5 ms keeps jitter low.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, GIL_SWITCH_INTERVAL))
        # What the process holds by now (numpy, torch, MuJoCo, the drivers) lives for the whole
        # run; a full collection walking it takes tens of ms (33 ms with MuJoCo imported, ~75 ms
        # with torch), a tick or more. Out of the collector's reach while the loop runs.
        gc.collect()
        gc.freeze()
        try:
            if self.stop_reason is None:
                self._enable_torque(present)
                self._run_phases(present, duration, report)
            else:  # asked to stop before torque was ever on: leave it off
                report.ended = self.stop_reason
        except HexbotError as e:  # torque could not come on, or the bus went away while sitting down
            report.ended, report.failed = f"error: {e}", True
        finally:
            sys.setswitchinterval(switch_interval)
            gc.unfreeze()
            report.torque_unconfirmed = self.hardware.disable_torque()
            report.torque_off = not report.torque_unconfirmed
            report.cpu_s = round(time.process_time() - cpu0, 3)
            report.wall_s = round(time.perf_counter() - wall0, 3)
            report.peak_rss_mb = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        return report

    def _plan_reads(self) -> list[str]:
        """Time the feedback reads before torque comes on, set the floor of reads every tick makes
        (`_least_reads`), and tell whether each servo will be read often enough for the silence
        bound: raises HexbotError when it cannot be, returns the warnings (a bound one lost reply
        would break, a slow bus and what to change)."""
        plan = self.hardware.plan_reads(self._budget())
        bound = self.config.silence_timeout
        wanted = math.ceil(plan.servos * self.config.reads_per_silence * self.period / bound)
        self._least_reads = max(1, min(wanted, plan.reads_per_tick, plan.servos))
        revisit = plan.revisit_s(self.period)
        timed = f"a read takes {1e3 * plan.read_s:.1f} ms, " if plan.read_s is not None else ""
        pace = (f"{timed}{plan.reads_per_tick} of {plan.servos} servos are read a tick at {self.config.rate:g} Hz, "
                f"so each is read every {revisit:.2f} s")
        fix = plan.advice or "read faster (the servos' return delay 0, the adapter's latency timer 1 ms)"
        if revisit > bound:
            raise HexbotError(f"cannot start: {pace}, longer than the {bound:g} s a servo may stay silent; {fix}")
        warnings, unheard = [], plan.unheard_after_a_loss_s(self.period)
        if unheard > bound:
            warnings.append(f"{pace}: one lost reply leaves a servo unheard for {unheard:.2f} s, more than the "
                            f"{bound:g} s silence bound, and stops the run; {fix}")
        elif plan.advice:
            warnings.append(plan.advice)
        return warnings

    def _budget(self) -> BusBudget:
        """The bus's share of the next tick: bus_share of the period, less the tick's own work
        (its typical time: a tick preempted now and then is what the rest of the period is for)."""
        work = self.work_time.mean or 0.0
        return BusBudget(self.config.bus_share * self.period - work, self.clock.now, self._least_reads)

    def _run_phases(self, present: np.ndarray, duration: float, report: RunReport) -> None:
        """The start ramp, the walk, and the stop ramp, which runs however the first two end.

        An exception in the start or the walk (a gait's bug, a pose it cannot reach, a bus that
        failed) ends them as a fault would: the robot sits down through the stop ramp while the
        bus still answers, and the report tells the error (a bug's traceback too). Only a bus
        that fails in the stop ramp as well leaves the robot where it is, torque then cut.
        KeyboardInterrupt (a second stop signal) is not caught: it means stop at once.
        """
        loop = RateLoop(self.period, self.clock)
        health = ServoHealth(self.robot, self.config.silence_timeout, self.clock.now())
        self.safety.reset(present)
        error: Exception | None = None
        try:
            first = self.gait.start(self.commands.command(0.0))
            report.start_ticks = self._drive(loop, "start", ramp(self.safety.last, first, self.config), health)
            if self.stop_reason is None:
                self._phase("gait")
                report.ticks = self._drive(loop, "gait", self._walk(duration), health)
        except Exception as e:  # noqa: BLE001 - whatever went wrong, the robot sits down before it is told
            error = e
            self.request_stop(f"error: {describe_error(e)}", fault=True)
            if not isinstance(e, HexbotError):
                report.traceback = traceback.format_exc()
        self.drive = None
        report.ended = self.stop_reason or "completed"
        report.failed = self.stopped_on_fault
        try:
            # The stop ramp ignores further stop requests, and a listener that fails in it is
            # dropped (_listen): sitting down is the safe way out.
            self._phase("stop", guarded=True)
            report.stop_ticks = self._drive(loop, "stop", ramp(self.safety.last, self._rest(), self.config), health,
                                            stoppable=False)
        except HexbotError as e:  # the bus no longer answers: the robot stays where it is, torque is cut
            if error is None:
                report.ended = f"error: {e}"
            report.failed = True
            report.sat_down = False
        else:
            report.sat_down = True
        finally:
            if self.listener_error is not None and report.traceback is None:
                report.traceback, report.failed = self.listener_error, True
            report.missed_deadlines = loop.missed
            report.tick_jitter_ms = percentiles_ms(loop.jitter)
            report.bus_cycle_ms = percentiles_ms(self.bus_times)
            report.clamped_ticks = self.safety.clamped_ticks
            report.feedback_age = health.feedback_age()
            ticked = report.start_ticks + report.ticks + report.stop_ticks
            report.reads_per_s = round(health.reads / (ticked * self.period), 1) if ticked else 0.0
            report.faults = list(health.records.values())
            report.max_temperature_c = health.max_temperature
            report.min_voltage_v = health.min_voltage

    def _walk(self, duration: float | None) -> Callable[[float], np.ndarray | None]:
        """The gait phase as a motion: each tick asks the source for the command in force and
        steps the gait from the previous tick under it; the first tick (t = 0) is the start pose."""
        walked = 0.0

        def motion(tau: float) -> np.ndarray | None:
            nonlocal walked
            t = tau - self.period  # the first gait tick is t = 0
            if duration is not None and t >= duration - 1e-9:
                return None
            try:
                self.drive = self.commands.command(t)
            except EndOfCommands as end:  # the source's driver is done, or gone
                self.request_stop(str(end))
                return None
            angles = self.gait.step(t - walked, self.drive)
            walked = t
            return angles

        return motion

    def _phase(self, name: str, guarded: bool = False) -> None:
        if self.on_phase is not None:
            self._listen(self.on_phase, name, guarded)

    def _listen(self, listener: Callable, what, guarded: bool) -> None:
        """Tell a listener; `guarded` (the stop phase), one that fails is dropped for the rest of
        the run instead of ending the stop ramp, and its traceback goes to the report."""
        if not guarded:
            listener(what)
            return
        try:
            listener(what)
        except Exception:  # noqa: BLE001 - the robot sits down first; the error is reported after
            self.listener_error = self.listener_error or traceback.format_exc()
            if listener is self.on_tick:
                self.on_tick = None
            else:
                self.on_phase = None

    def _drive(self, loop: RateLoop, phase: str, motion: Callable[[float], np.ndarray | None],
               health: ServoHealth, stoppable: bool = True) -> int:
        """Tick `motion` until it returns None; returns the number of ticks.

        `motion` maps the time since the phase began (one period at the first tick) to joint
        targets. Every read goes to `health`; when `stoppable`, a stop request or a persistent
        fault ends the phase early (the stop phase is not: sitting down is the safe way out, its
        faults are only recorded, and a tick observer that fails in it is dropped: _listen).
        """
        t_begin = loop.k * self.period
        ticks = 0
        while not (stoppable and self.stop_reason is not None):
            missed = loop.missed
            t = loop.wait()
            awake = self.clock.now()
            woke = TickRecord(phase, loop.k, t, loop.t0 + t, loop.jitter[-1], loop.missed - missed)
            target = motion(t - t_begin)
            if target is None:
                self._observe(woke, guarded=not stoppable)
                break
            record = self._tick(target, woke, health)
            self._observe(record, guarded=not stoppable)
            ticks += 1
            now = self.clock.now()
            fault = health.persistent_fault(now) if stoppable else None
            if fault:
                self.request_stop(f"fault: {fault}", fault=True)
            self.work_time.add(now - awake - record.bus)
        return ticks

    def _observe(self, record: TickRecord, guarded: bool = False) -> None:
        if self.on_tick is not None:
            self._listen(self.on_tick, record, guarded)

    def _tick(self, target: np.ndarray, woke: TickRecord, health: ServoHealth) -> TickRecord:
        """Send the goals and take this tick's feedback; returns what was done."""
        clamped = self.safety.clamped_ticks
        command = self.safety(target)
        budget = self._budget()
        feeling = self._feeling if woke.phase == "gait" else None
        first = feeling.wanted_reads() if feeling else ()  # the gait's own work: before the bus is timed
        begin = self.clock.now()
        reads = tuple(self.hardware.cycle(command, budget, first))
        end = self.clock.now()
        for read in reads:
            health.observe(read, woke.time, end)
        health.tick_done(end)
        self.bus_times.append(end - begin)
        contacts = None
        if feeling:
            feeling.feel(command, reads)
            contacts = feeling.felt()
        return replace(woke, command=command, drive=self.drive, clamped=self.safety.clamped_ticks > clamped,
                       bus=end - begin, reads=reads, contacts=contacts)

    def _enable_torque(self, present: np.ndarray) -> None:
        # The servos' own speed limit backs up the software cap; the joints hold where they
        # stand as torque comes on (calibration turns them by hand while limp).
        self.hardware.set_speed_cap(self.robot.max_joint_speed)
        self.hardware.enable_torque(hold=present)

    def _rest(self) -> np.ndarray:
        if self.rest_pose is None:
            from hexbot.kinematics import rest_pose
            self.rest_pose = rest_pose(self.robot)
        return self.rest_pose


def describe_error(error: Exception) -> str:
    """An error as the run's end says it: a HexbotError's own line; anything else is a bug, said so."""
    if isinstance(error, HexbotError):
        return str(error)
    return f"{type(error).__name__}: {error} (a bug in hexbot; its traceback is in the report)"


@contextmanager
def stop_on_signals(runtime: Runtime) -> Iterator[None]:
    """The first stop signal (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT: hexbot.errors.STOP_SIGNALS): a safe
    stop (sit down, torque off). A second Ctrl-C, SIGTERM or SIGQUIT: stop at once.

    Handling the first signal as a flag, not an exception, keeps it from landing inside a bus
    transaction; the second raises StopSignal (a KeyboardInterrupt) so a user is never stuck, and
    the runtime's finally-block still disables torque. A hang-up never stops at once: one hang-up
    may arrive twice (from the kernel, and from the shell passing it on to its jobs), and a
    command source that owns the terminal (the keyboard's `hang_up`) takes it instead, to stand
    the robot before it sits down.
    """
    counts: Counter = Counter()

    def handler(signum, frame):
        if signum == signal.SIGHUP:
            hang_up = getattr(runtime.commands, "hang_up", None)
            if hang_up is not None:
                hang_up()
            else:
                runtime.request_stop(STOP_SIGNALS[signum])
            return
        counts[signum] += 1
        if runtime.stop_reason is not None and sum(counts.values()) > 1:
            raise StopSignal(signum)
        runtime.request_stop(STOP_SIGNALS[signum])

    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
