"""Real-time scheduling (hexbot.realtime): what a run asks for, what it got, what it gives back.

The figures of what it buys (missed deadlines and jitter beside busy processes) come from
tools/load_check.py --runs, never from a test. Here: the rules, on this machine's own scheduler
where it grants SCHED_FIFO (root does), and the refusals under a process stripped of the right.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading

import pytest
from process_helpers import assert_one_line_error, command_line, descendants
from waiting import wait_until

from hexbot import realtime
from hexbot.doctor.realtime import try_fifo
from hexbot.errors import HexbotError
from hexbot.realtime import Realtime, RealtimeRequest, Scheduling, parse_cpus

HEXBOT = [sys.executable, "-m", "hexbot"]


def locked_kb() -> int:
    """This process's locked memory (VmLck), kB."""
    status = open("/proc/self/status").read()
    return int(status.split("VmLck:")[1].split()[0])


needs_fifo = pytest.mark.skipif(try_fifo() is not None, reason="this machine does not grant SCHED_FIFO to the tests")
UNPRIVILEGED = ["setpriv", "--bounding-set=-sys_nice,-ipc_lock", "--inh-caps=-sys_nice,-ipc_lock"]
needs_setpriv = pytest.mark.skipif(shutil.which("setpriv") is None or os.geteuid() != 0,
                                   reason="needs root and setpriv to run hexbot without the right to SCHED_FIFO")


def test_a_request_is_checked_before_anything_starts():
    assert parse_cpus("1") == (1,) and parse_cpus("0-1,3") == (0, 1, 3)
    for bad in ("", "a", "3-1", "1,,2"):
        with pytest.raises(HexbotError, match="--cpus"):
            parse_cpus(bad)
    with pytest.raises(HexbotError, match="--rt-priority 0: SCHED_FIFO priorities are 1 to 99"):
        RealtimeRequest(priority=0)
    with pytest.raises(HexbotError, match="may run on CPUs"):
        RealtimeRequest(cpus=(4096,))
    with pytest.raises(HexbotError, match="choose one of try, require, off"):
        RealtimeRequest(mode="always")


@needs_fifo
def test_the_loop_gets_fifo_and_locked_memory_its_helpers_one_less_and_all_is_given_back():
    before = os.sched_getscheduler(0), os.sched_getaffinity(0)
    cpu = min(os.sched_getaffinity(0))
    scheduling = Scheduling(RealtimeRequest(priority=30, cpus=(cpu,)))
    helper_started = threading.Event()
    stop = threading.Event()
    with scheduling as got:
        assert got == Realtime("try", "SCHED_FIFO", 30, True, (cpu,), 29, None)
        assert got.word() == "realtime FIFO 30"
        assert os.sched_getscheduler(0) == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
        assert locked_kb() > 0
        helper = threading.Thread(target=lambda: (helper_started.set(), stop.wait(20)))
        helper.start()
        helper_started.wait(20)
        assert os.sched_getscheduler(helper.native_id) == os.SCHED_OTHER  # nothing inherits the loop's priority
        scheduling.arrange_threads()
        assert os.sched_getparam(helper.native_id).sched_priority == 29
        assert os.sched_getaffinity(helper.native_id) == before[1]  # the helpers keep every CPU
        assert os.sched_getaffinity(0) == {cpu}  # the loop is pinned
        child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                               capture_output=True, text=True, timeout=60)
        assert child.stdout.strip() == str(os.SCHED_OTHER)  # nor do the processes it starts
        stop.set()
        helper.join()
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before
    assert locked_kb() == 0


def test_try_says_what_it_could_not_have_and_require_refuses(monkeypatch):
    def refused(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    monkeypatch.setattr(realtime, "lock_memory", lambda: False)
    said = []
    with Scheduling(RealtimeRequest(), warn=said.append) as got:
        assert not got.fifo and not got.memory_locked and got.word() == "not realtime"
        assert "SCHED_FIFO priority 50 was refused (Operation not permitted)" in got.why_not
    assert len(said) == 1 and said[0].startswith("--realtime try: SCHED_FIFO priority 50 was refused")
    assert "docs/hardware.md, 'Real-time scheduling'" in said[0]
    with pytest.raises(HexbotError, match="^--realtime require: SCHED_FIFO priority 50 was refused"):
        Scheduling(RealtimeRequest("require")).__enter__()
    with Scheduling(RealtimeRequest("off"), warn=said.append) as got:
        assert got.word() == "not realtime (--realtime off)" and len(said) == 1  # asked nothing, said nothing


@needs_fifo
def test_a_fake_run_and_its_emulators_keep_time_on_fifo(tmp_path):
    report_path, log_path = tmp_path / "r.json", tmp_path / "r.mcap"
    process = subprocess.Popen([*HEXBOT, "run", "--backend", "fake", "--duration", "60", "--report", str(report_path),
                                "--log", str(log_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: log_path.exists() and log_path.stat().st_size > 20_000, "the run's first flushes", 60)
        emulators = [pid for pid in descendants(process.pid) if "hexbot emulate" in command_line(pid)]
        policies = {os.sched_getscheduler(pid) & ~os.SCHED_RESET_ON_FORK for pid in emulators}
        priorities = {os.sched_getparam(pid).sched_priority for pid in emulators}
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert len(emulators) == 2 and policies == {os.SCHED_FIFO} and priorities == {50}
    report = json.loads(report_path.read_text())
    assert report["realtime"]["policy"] == "SCHED_FIFO" and report["realtime"]["priority"] == 50
    assert report["realtime"]["memory_locked"] and report["realtime"]["helper_priority"] == 49
    assert ", realtime FIFO 50, " in out


@needs_setpriv
def test_without_the_right_try_walks_at_normal_priority_and_require_refuses_before_anything_starts(tmp_path):
    report_path = tmp_path / "r.json"
    tried = subprocess.run([*UNPRIVILEGED, *HEXBOT, "run", "--duration", "0.5", "--report", str(report_path)],
                           capture_output=True, text=True, timeout=120)
    assert tried.returncode == 0, tried.stderr
    warnings = [line for line in tried.stderr.splitlines() if "--realtime try" in line]
    assert len(warnings) == 1 and "to grant it, see docs/hardware.md" in warnings[0]
    assert ", not realtime, " in tried.stdout
    assert json.loads(report_path.read_text())["realtime"]["policy"] == "SCHED_OTHER"
    required = subprocess.run([*UNPRIVILEGED, *HEXBOT, "run", "--realtime", "require"], capture_output=True,
                              text=True, timeout=120)
    assert_one_line_error(required, "--realtime require: SCHED_FIFO priority 50 was refused")


def test_a_simulated_clock_asks_for_nothing_and_refuses_require():
    from hexbot.assembly import STEPPED_NOT_REALTIME, RunSpec, _scheduling

    with pytest.raises(HexbotError, match="no deadlines to keep"):
        _scheduling(RunSpec(backend="sim", fast=True, realtime=RealtimeRequest("require")), print)
    with _scheduling(RunSpec(backend="sim", fast=True), print) as got:
        assert not got.fifo and got.why_not == STEPPED_NOT_REALTIME and got.word() == "not realtime"


DRIVERS = """/dev/tty             /dev/tty        5       0 system:/dev/tty
serial_8250          /dev/ttyS       4      64 serial
usbserial            /dev/ttyUSB   188 0-511 serial
pty_slave            /dev/pts      136 0-1048575 pty:slave
"""


def test_a_serial_device_is_traced_to_its_tty_drivers_workqueue():
    # /proc/tty/drivers names the driver and its devices; the workqueue is "<devices>-<driver>".
    assert realtime.driver_workqueue(188, 3, DRIVERS) == "ttyUSB-usbserial"
    assert realtime.driver_workqueue(4, 64, DRIVERS) == "ttyS-serial_8250"
    assert realtime.driver_workqueue(136, 7, DRIVERS) == "pts-pty_slave"  # a name no workqueue has
    assert realtime.driver_workqueue(99, 0, DRIVERS) is None
    controller, terminal = os.openpty()
    try:
        assert realtime.tty_workqueue(os.ttyname(terminal)) is None  # a pty's: the system's unbound pool
    finally:
        os.close(controller)
        os.close(terminal)
    if os.path.exists("/dev/ttyS0") and (realtime.WORKQUEUES / "ttyS-serial_8250").is_dir():
        assert realtime.tty_workqueue("/dev/ttyS0") == "ttyS-serial_8250"  # a kernel with per-driver workqueues


def kworker_nices() -> dict[int, int]:
    return {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid, name in realtime._kernel_threads()
            if name.startswith("kworker/u")}


# Alone: the system's unbound kworkers are every process's, and every real-time run lifts and gives
# them back (a fake run beside this test would give them back under it); this test sets them too.
@pytest.mark.alone
@needs_fifo
def test_a_pseudo_terminals_workers_run_at_nice_minus_20_for_the_run_then_as_before():
    controller, terminal = os.openpty()
    found = kworker_nices()
    for tid in found:  # from a known nice, whatever a run killed before left them at
        os.setpriority(os.PRIO_PROCESS, tid, 0)
    before = kworker_nices()
    try:
        scheduling = Scheduling(RealtimeRequest())
        with scheduling:
            scheduling.lift_port_workers([os.ttyname(terminal), None])
            assert scheduling.got.port_workers == {realtime.UNBOUND_POOL: "nice -20"}
            during = kworker_nices()
            lifted = [tid for tid in before if tid in during]
            assert lifted and all(during[tid] == realtime.WORKER_NICE for tid in lifted)
        after = kworker_nices()
        assert all(after[tid] == before[tid] == 0 for tid in lifted if tid in after)
    finally:
        for tid, nice in found.items():
            try:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            except ProcessLookupError:
                pass
        os.close(controller)
        os.close(terminal)
