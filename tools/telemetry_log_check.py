"""Open a closed run log with the `mcap` package's own reader, decode it, and print what it holds.

Independent of hexbot's reader: the indexed reader of `mcap` (make_reader, summary statistics)
and the ROS 2 decoder of `mcap-ros2-support`. Prints every channel with its schema, message
count and rate over the log's span, decodes every sensor_msgs/JointState message, counts the
loop's ticks by phase, and the IMU's rate on its stamps.

    python tools/telemetry_log_check.py run.mcap
"""

from __future__ import annotations

import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main(path: str) -> None:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        stats = summary.statistics
        span = (stats.message_end_time - stats.message_start_time) * 1e-9
        print(f"{path}: profile {reader.get_header().profile!r}, {stats.message_count} messages over {span:.2f} s, "
              f"{stats.chunk_count} chunks, metadata {[m.name for m in reader.iter_metadata()]}")
        for channel_id, channel in sorted(summary.channels.items()):
            schema = summary.schemas[channel.schema_id]
            count = stats.channel_message_counts.get(channel_id, 0)
            print(f"  {channel.topic:26s} {count:7d} msgs {count / span:7.2f} Hz  {schema.name} "
                  f"[{schema.encoding}/{channel.message_encoding}]")
        phases, decoded, imu_stamps = Counter(), Counter(), []
        for _, channel, message, ros in reader.iter_decoded_messages():
            if channel.topic == "/loop/tick" and ros.ticked:
                phases[ros.phase] += 1
            elif channel.topic in ("/joint_commands", "/joint_states"):
                assert len(ros.name) == len(ros.position), "a JointState with unequal arrays"
                decoded[channel.topic] += 1
            elif channel.topic == "/imu":
                imu_stamps.append(ros.header.stamp.sec + ros.header.stamp.nanosec * 1e-9)
    print(f"decoded with mcap-ros2-support: {dict(decoded)} JointState messages")
    print(f"ticks by phase: {dict(phases)}")
    if len(imu_stamps) > 1:
        print(f"IMU: {len(imu_stamps)} samples, {(len(imu_stamps) - 1) / (imu_stamps[-1] - imu_stamps[0]):.3f} Hz "
              "on the device clock")


if __name__ == "__main__":
    main(sys.argv[1])
