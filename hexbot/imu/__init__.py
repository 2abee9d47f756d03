"""The IMU's domain: what a sample means (sample.py) and the paper's stability indicators
computed from samples (stability.py). No wire format, no ports: the drivers, the emulator and
the telemetry build on this package, never the other way round."""
