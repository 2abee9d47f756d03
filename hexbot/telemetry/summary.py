"""The run's summary from its log: the run report's figures, computed again from the ticks.

What the ticks tell (ticks per phase, missed deadlines, jitter and bus time percentiles, clamped
ticks, servo faults, hottest servo, lowest voltage) is recomputed from /loop/tick and
/servo_health by the runtime's own rules, so it holds for a log cut short too, up to its last
flush. What only the end of a run tells (how it ended, torque off, CPU time, the bus counters,
the IMU indicators) comes from the report the run wrote as it closed the log; a truncated log
has none, and its IMU indicators are computed from the logged samples of the walk.

The commands the walk followed (/cmd) are told apart from the report: `command_changes` gives
the first and each change, with its tick's time.
"""

from __future__ import annotations

from hexbot.drivers.ax12 import decode_errors
from hexbot.hardware import ALARMS
from hexbot.runtime import FaultRecord, percentiles_ms
from hexbot.telemetry import schemas
from hexbot.telemetry.reader import RunLog, TickCommand

FROM_TICKS = ("ticks", "start_ticks", "stop_ticks", "missed_deadlines", "tick_jitter_ms", "bus_cycle_ms",
              "clamped_ticks", "faults", "max_temperature_c", "min_voltage_v")
"""Report fields recomputed from the logged ticks."""
FROM_RUN = ("gait", "rate_hz", "duration_s", "backend", "port", "robot")
"""Report fields the log's run metadata holds from its start."""
FROM_END = ("ended", "failed", "torque_off", "torque_unconfirmed", "wall_s", "cpu_s", "peak_rss_mb", "bus", "imu")
"""Report fields only the run's end tells: taken from the report record written at close, like any
other field it holds that the ticks and the run metadata do not give."""

SUMMARY_TOPICS = (schemas.LOOP_TICKS.topic, schemas.SERVO_HEALTH_CHANNEL.topic, schemas.WALK_COMMANDS.topic,
                  schemas.IMU_DATA.topic, schemas.IMU_FREE_ACCELERATION.topic)


def tick_figures(log: RunLog) -> dict:
    """The FROM_TICKS figures, by the rules the runtime counts them with (hexbot.runtime)."""
    ticks = log.topic(schemas.LOOP_TICKS)
    per_phase = {"start": 0, "gait": 0, "stop": 0}
    jitter, bus, tick_of = [], [], {}
    missed = clamped = 0
    for m in ticks:
        t = m.msg
        jitter.append(t.jitter)
        missed += t.missed
        tick_of[t.index] = t
        if t.ticked:
            per_phase[t.phase] += 1
            bus.append(t.bus)
            clamped += t.clamped
    faults: dict[tuple[int, str], FaultRecord] = {}
    hottest = lowest = None
    for m in log.topic(schemas.SERVO_HEALTH_CHANNEL):
        h = m.msg
        tick = tick_of.get(h.tick)
        if tick is None:
            continue
        for i, servo_id in enumerate(h.id):
            failure = schemas.RESULT_NAMES[h.result[i]]
            kinds = [failure] if failure else [e for e in decode_errors(h.error[i]) if e in ALARMS]
            if not failure:
                hottest = h.temperature[i] if hottest is None else max(hottest, h.temperature[i])
                lowest = h.voltage[i] if lowest is None else min(lowest, h.voltage[i])
            for kind in kinds:
                record = faults.setdefault((servo_id, kind), FaultRecord(servo_id, h.name[i], kind,
                                                                         first_s=round(tick.time, 3)))
                record.count += 1
    return {"ticks": per_phase["gait"], "start_ticks": per_phase["start"], "stop_ticks": per_phase["stop"],
            "missed_deadlines": missed, "tick_jitter_ms": percentiles_ms(jitter), "bus_cycle_ms": percentiles_ms(bus),
            "clamped_ticks": clamped, "faults": [vars(f) for f in faults.values()],
            "max_temperature_c": hottest, "min_voltage_v": lowest}


def command_changes(log: RunLog) -> list[TickCommand]:
    """The walk's commands as they changed: the first gait tick's, then each tick whose command
    differs from the tick before's (a constant command is one entry; a log without /cmd, none)."""
    changes: list[TickCommand] = []
    for logged in log.commands():
        if not changes or logged.command != changes[-1].command:
            changes.append(logged)
    return changes


def summarize(log: RunLog) -> dict:
    """The run report as the log tells it; equal to the report JSON of the same run when it was closed.

    A truncated log's summary says so in `ended`, leaves the end-of-run fields None and has
    `truncated` set, with the IMU indicators from the logged samples.
    """
    run = log.run
    end = log.report
    summary = {key: value for key, value in (end or {}).items() if key != "log"}
    summary.update({key: run.get(key) for key in FROM_RUN})
    summary.update(tick_figures(log))
    if end is not None:
        return summary
    last = log.topic(schemas.LOOP_TICKS)
    where = f"after {last[-1].msg.time:.2f} s of the loop" if last else "before the loop's first tick"
    state = "truncated (the run did not close it)" if log.truncated else "closed without a run report (aborted)"
    summary.update(dict.fromkeys(FROM_END))
    summary["ended"] = f"unknown: the log was {state}; it ends {where}"
    summary["imu"] = imu_figures(log)
    summary["truncated"] = log.truncated
    return summary


def disagreements(log: RunLog) -> list[str]:
    """Figures the ticks give differently from the run's own report (records lost on the way)."""
    end = log.report
    if end is None:
        return []
    figures = tick_figures(log)
    return [f"{key}: the log's ticks give {figures[key]!r}, the run reported {end.get(key)!r}"
            for key in FROM_TICKS if key in end and figures[key] != end[key]]


def imu_figures(log: RunLog) -> dict | None:
    """The paper's stability indicators over the logged walk (the gait phase's ticks)."""
    from hexbot.imu.stability import stability

    walk = walk_imu_samples(log)
    return stability(walk).to_dict() if walk else None


def walk_imu_samples(log: RunLog) -> list:
    """The logged IMU samples of the walk (the gait phase's ticks) as ImuSamples, times in s on the
    log's clock: what the stability indicators are computed from, for figures to draw the same samples."""
    from hexbot.imu.sample import ImuSample

    gait = [m.log_time for m in log.topic(schemas.LOOP_TICKS) if m.msg.phase == "gait"]
    samples = log.topic(schemas.IMU_DATA)
    if not gait or not samples:
        return []
    free = {m.log_time: m.msg.vector for m in log.topic(schemas.IMU_FREE_ACCELERATION)}
    walk = []
    for m in samples:
        if not gait[0] <= m.log_time <= gait[-1]:
            continue
        q, a, f = m.msg.orientation, m.msg.linear_acceleration, free.get(m.log_time)
        walk.append(ImuSample(packet_counter=m.sequence, time=m.log_time * 1e-9, quaternion=(q.w, q.x, q.y, q.z),
                              acceleration=(a.x, a.y, a.z),
                              free_acceleration=(f.x, f.y, f.z) if f is not None else None))
    return walk
