"""`hexbot run --backend fake --adapter-latency MS` end to end: the fake robot behind an emulated
FTDI adapter, the reads that fit it, and what the run tells the user about it."""

from __future__ import annotations

import json
import subprocess
import sys

HEXBOT = [sys.executable, "-m", "hexbot"]


def hexbot(*args, timeout=120):
    return subprocess.run([*HEXBOT, *args], capture_output=True, text=True, timeout=timeout)


def test_behind_a_16_ms_adapter_the_run_reads_once_a_tick_and_says_to_set_the_timer_to_1_ms(tmp_path):
    report_path = tmp_path / "report.json"
    result = hexbot("run", "--backend", "fake", "--duration", "1", "--adapter-latency", "16",
                    "--report", str(report_path))
    assert result.returncode == 0, result.stderr
    report = json.loads(report_path.read_text())
    # Said before torque came on, and kept in the report.
    warning = next(line for line in result.stderr.splitlines() if "latency timer to 1 ms" in line)
    assert warning.startswith("hexbot: warning: ") and report["warnings"]
    assert report["ended"] == "completed" and report["torque_off"]
    # A read waits up to 16 ms for the adapter's timer: about one read a tick. A second one fits
    # a tick's budget only after a run of reads that happened to meet the timer early (it ticks
    # every 16 ms from its last transfer, the loop every 20 ms), so now and then.
    ticks = report["start_ticks"] + report["ticks"] + report["stop_ticks"]
    assert 50.0 <= report["reads_per_s"] <= 55.0 and ticks > 0
    assert len(report["feedback_age"]) == 18
    assert f"{report['reads_per_s']:.0f} reads/s, feedback age p99" in result.stdout


def test_an_adapter_latency_is_refused_where_it_cannot_apply():
    result = hexbot("run", "--backend", "hardware", "--port", "/dev/null", "--adapter-latency", "4")
    assert result.returncode == 2 and "--adapter-latency" in result.stderr and "Traceback" not in result.stderr
    result = hexbot("run", "--backend", "fake", "--adapter-latency", "300")
    assert result.returncode == 2 and "1 to 255 ms" in result.stderr
    result = hexbot("emulate", "servos", "--adapter-latency", "0.5")
    assert result.returncode == 2 and "1 to 255 ms" in result.stderr
