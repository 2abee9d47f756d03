"""`hexbot emulate servos|imu`: an emulated device on a pseudo-terminal, for hexbot or any other tool.

Each prints its device path on the first line of stdout and serves until SIGINT or SIGTERM;
`hexbot run --backend fake` starts them this way in child processes (hexbot.fakes.process).
The emulators' option parsers are light (no numpy, no pyserial) so `hexbot --help` stays fast.
"""

from __future__ import annotations


def register(commands) -> None:
    from hexbot.fakes import imu_emulator, servo_emulator

    emulate = commands.add_parser("emulate", help="run an emulated device for other tools to talk to")
    devices = emulate.add_subparsers(dest="device", required=True, parser_class=type(emulate))
    servos = devices.add_parser("servos", help="18 AX-12A servos speaking Protocol 1.0 on a pseudo-terminal; "
                                "prints its path first, serves until Ctrl-C")
    servo_emulator.add_arguments(servos)
    servos.set_defaults(handler=servo_emulator.serve)
    imu = devices.add_parser("imu", help="an XSens MTi-30 speaking Xbus on a pseudo-terminal; prints its path "
                             "first, serves until Ctrl-C")
    imu_emulator.add_arguments(imu)
    imu.set_defaults(handler=imu_emulator.serve)
