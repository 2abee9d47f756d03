"""Run logs people can open: MCAP files with ROS 2 messages, their summary, and figures.

- `schemas`: the channels (topics) of a log and their ROS 2 message definitions, in one place;
- `messages`: hexbot's records (loop ticks, IMU samples, tracked rows) as those messages;
- `writer`: `TelemetryLog`, written by a child process off the control loop, flushed every
  second so a killed run keeps all but its last second;
- `reader`: `read_log`, for closed and truncated logs alike;
- `summary`: the run report recomputed from a log;
- `plots`: the figures of `hexbot plot` (matplotlib, imported only there);
- `cli`: `hexbot report` and `hexbot plot`.

See docs/telemetry.md for the channels, the durability rules and how to open a log in Foxglove.
"""
