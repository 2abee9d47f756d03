"""The log commands: `hexbot report FILE.mcap` and `hexbot plot FILE.mcap`.

mcap and matplotlib are imported when a command runs, so `hexbot --help` stays fast.
"""

from __future__ import annotations

import json
from pathlib import Path

from hexbot.cli.options import EXIT_OK

REPORT_HELP = "summarize a run log (.mcap): the run report's figures, recomputed from the log"
REPORT_DESCRIPTION = (
    "Read a run log written by 'hexbot run --log' and print the run's summary: ticks, missed deadlines, "
    "tick jitter and bus time percentiles, faults, how the run ended. The timing and fault figures are "
    "recomputed from the logged ticks, so a log cut short by a crash or kill -9 still gives them, up to "
    "its last flush (at most a second before the end); such a log is reported as truncated.")
COMMANDS_SHOWN = 10  # changes of the walking command `hexbot report` prints
PLOT_HELP = "draw the figures of a run log (.mcap) as PNG files (needs matplotlib)"
PLOT_DESCRIPTION = (
    "Draw a run log's figures: joint commands against measured positions for each leg, phase portraits "
    "of the joint pairs (coxa-femur, femur-tibia, tibia-coxa), IMU pitch, roll and vertical acceleration, "
    "the tracked path and speed (logs of 'hexbot track --log'), and the loop's tick jitter.")


def register(commands) -> None:
    add_report_arguments(commands.add_parser("report", help=REPORT_HELP, description=REPORT_DESCRIPTION))
    add_plot_arguments(commands.add_parser("plot", help=PLOT_HELP, description=PLOT_DESCRIPTION))


def add_report_arguments(parser) -> None:
    parser.add_argument("log", type=Path, metavar="FILE.mcap", help="run log from 'hexbot run --log'")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON (the run report's layout)")
    parser.set_defaults(handler=cmd_report)


def cmd_report(args) -> int:
    """`hexbot report`: the run's summary from its log."""
    from hexbot.runtime import FaultRecord, RunReport
    from hexbot.telemetry.reader import read_log
    from hexbot.telemetry.summary import SUMMARY_TOPICS, command_changes, disagreements, summarize

    log = read_log(args.log, topics=SUMMARY_TOPICS)
    if log.run.get("kind") == "track":
        return _report_track(log, args.json)
    summary = summarize(log)
    if args.json:
        print(json.dumps(summary, indent=2))
        return EXIT_OK
    fields = {k: v for k, v in summary.items() if k in RunReport.__dataclass_fields__ and v is not None}
    fields["faults"] = [FaultRecord(**f) for f in summary["faults"]]
    # How the run ended, its CPU time and torque off are told at its end only.
    print(RunReport(**fields).summary_line(end_known=log.report is not None))
    _print_contents(log)
    run = log.run
    gait = run.get("gait_params") or (f"model {run.get('model')} sha256 {run.get('model_sha256')}"
                                      if run.get("model") else "")
    print(f"gait {summary['gait']} {gait}; robot {summary['robot']}; hexbot {run.get('hexbot_version')}")
    imu = summary.get("imu")
    if imu:
        print(f"IMU over the walk: {imu['samples']} samples at {imu['sample_rate_hz']} Hz, "
              f"{imu['dropped_samples']} dropped; var acc_z {imu['acc_z_var']} m^2/s^4, "
              f"pitch {imu['pitch_var']} rad^2, roll {imu['roll_var']} rad^2")
        if imu.get("body"):
            print(f"  the IMU's body: {imu['body']}")
    for f in summary["faults"]:
        print(f"fault: servo {f['servo']} ({f['joint']}) {f['kind']} x{f['count']}, first at {f['first_s']} s")
    changes = command_changes(log)
    for change in changes[:COMMANDS_SHOWN]:
        print(f"command from {change.time:.2f} s: {change.command.line()}")
    if len(changes) > COMMANDS_SHOWN:  # a joystick's stream changes it every tick: /cmd has them all
        print(f"  and {len(changes) - COMMANDS_SHOWN} more changes of the command (all in /cmd)")
    written = (log.report or {}).get("log")
    if written and written.get("dropped"):
        print(f"warning: the run dropped {written['dropped']} records its log's writer fell too far behind to take")
    for line in disagreements(log):
        print(f"warning: {line}")
    return EXIT_OK


def _print_contents(log) -> None:
    state = (f"truncated: read up to its last complete record ({log.readable} of {log.size} bytes)"
             if log.truncated else "closed")
    print(f"{log.path}: {state}; {sum(log.counts.values())} messages")
    for topic, count in sorted(log.counts.items()):
        print(f"  {topic:26s} {count:7d}  {log.schemas.get(topic, '')}")


def _report_track(log, as_json: bool) -> int:
    """A `hexbot track --log` file: the trial's summary, as `hexbot track` printed it."""
    from hexbot.errors import HexbotError
    from hexbot.vision.trial import Gap, TrialSummary

    if log.report is None:
        raise HexbotError(f"{log.path}: a track log without its summary (the trial did not finish writing it)")
    summary = {k: v for k, v in log.report.items() if k != "log"}
    if as_json:
        print(json.dumps(summary, indent=2))
        return EXIT_OK
    fields = {**summary, "gaps": [Gap(g["start"], g["end"], g["frames"], g.get("jump")) for g in summary["gaps"]]}
    print("\n".join(TrialSummary(**fields).lines()))
    _print_contents(log)
    return EXIT_OK


def add_plot_arguments(parser) -> None:
    parser.add_argument("log", type=Path, metavar="FILE.mcap", help="run log from 'hexbot run --log' or 'hexbot track --log'")
    parser.add_argument("--out", type=Path, default=Path("."), help="directory for the PNG files, made (with its "
                        "parents) if missing (default: .)")
    parser.add_argument("--window", type=float, default=4.0,
                        help="seconds of walking drawn in the joint figures (default: 4)")
    parser.set_defaults(handler=cmd_plot)


def cmd_plot(args) -> int:
    """`hexbot plot`: the log's figures as PNG files in --out, which is made if missing."""
    from hexbot.errors import HexbotError
    from hexbot.telemetry.plots import plot_log
    from hexbot.telemetry.reader import read_log

    if args.out.exists() and not args.out.is_dir():
        raise HexbotError(f"--out {args.out}: a file, not a directory")
    if not args.window > 0:
        raise HexbotError(f"--window {args.window}: must be positive")
    log = read_log(args.log)  # a log that cannot be read leaves no empty folder behind
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HexbotError(f"--out {args.out}: cannot make the directory ({e.strerror or e})") from None
    for path in plot_log(log, args.out, window=args.window):
        print(path)
    return EXIT_OK
