"""What every test gets: a machine of its own, whatever the developer's, and the machine to itself
when it needs that; and what several test files read, made once.

No test reads the developer's configuration (~/.config/hexbot/config.toml): HEXBOT_CONFIG points
at a file that does not exist, in the test's own folder, and the hexbot subprocesses a test starts
inherit it. In the test's own process no USB serial adapter is plugged in and neither
/dev/hexbot-servos nor /dev/hexbot-imu is there (hexbot.drivers.adapters finds nothing); a
subprocess would see the machine's, so a test that lets hexbot look for a port runs it in process.
A test that wants a configuration, an adapter or a udev name sets it up itself.

The tests start hundreds of hexbot processes (runs, emulators, simulators, commands refused in
one line). Where the environment says not to write bytecode (PYTHONDONTWRITEBYTECODE), each of
them would compile the hexbot modules it imports from source; they are compiled once, before the
first test, and every process reads them.

The suite runs on three pytest-xdist workers (addopts in pyproject.toml), so three tests run at once.
A test marked `alone` changes or checks what belongs to the whole system, not to its processes
(the kernel's own threads, say): it runs while no other test of the run does. It waits at the door
for the tests running on the other workers to end, and no test enters after it until it is done.

What the test process holds when a test starts (the collected suite: every test module, torch,
MuJoCo) is out of the garbage collector's reach for the test (gc.freeze), as a run puts what its
process holds: a run in the test's process collects what the test made, not the whole harness.
"""

from __future__ import annotations

import compileall
import fcntl
import gc
from contextlib import contextmanager
from pathlib import Path

import pytest


def pytest_configure(config):
    if hasattr(config, "workerinput"):  # a worker: the process that started it has done it
        return
    import hexbot

    compileall.compile_dir(Path(hexbot.__file__).parent, quiet=2)  # what is up to date is left as it is


@pytest.fixture(autouse=True)
def own_machine(tmp_path, monkeypatch):
    from hexbot.drivers import adapters

    monkeypatch.setenv("HEXBOT_CONFIG", str(tmp_path / "hexbot-config" / "config.toml"))
    monkeypatch.setattr("serial.tools.list_ports.comports", lambda include_links=False: [])
    monkeypatch.setattr(adapters, "STABLE_SERVO_PORT", str(tmp_path / "no-hexbot-servos"))
    monkeypatch.setattr(adapters, "STABLE_IMU_PORT", str(tmp_path / "no-hexbot-imu"))


@pytest.fixture(autouse=True)
def harness_out_of_the_collectors_reach():
    """A run (hexbot.runtime.Runtime.run, hexbot.sim.serve.SimulatedRobot) collects every
    collectable object of its process before it freezes them for its loop. In a pytest worker
    that is the whole collected suite, some 265,000 objects: 0.1-0.5 s a run, and tens of runs
    are made in process. Frozen while the test runs, they are not walked; given back after it,
    whatever a run of the test did with the freeze."""
    gc.freeze()
    yield
    gc.unfreeze()


@pytest.fixture(scope="session")
def dataset():
    """The CPG's training set recorded from the IK gait on the shipped robot (record_ik), once for
    every test file that reads it; no test changes it."""
    from hexbot.training.ik_dataset import record_ik
    from hexbot.robot import load_robot

    return record_ik(load_robot())


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    # Around the whole test, its setup and teardown included: a module's fixtures are set up and
    # torn down in the turn of the test that needs them first or last.
    with turn(item.config, alone=item.get_closest_marker("alone") is not None):
        yield


@contextmanager
def turn(config, alone: bool):
    """A test's turn: beside the other workers' tests, or, `alone`, with the run to itself. Two
    file locks in the run's temporary folder, which the workers share: the room, which every test
    holds while it runs (shared, or exclusive if alone), and the door, which a test passes to
    enter and an alone test holds while it waits for the room and runs, so a test that keeps
    coming cannot keep it waiting."""
    if not hasattr(config, "workerinput"):  # one process: no test runs beside another
        yield
        return
    folder = Path(config.option.basetemp).parent  # each worker's is a folder of the run's
    with open(folder / "door.lock", "a") as door, open(folder / "room.lock", "a") as room:
        fcntl.flock(door, fcntl.LOCK_EX)
        fcntl.flock(room, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(door, fcntl.LOCK_UN)
        yield  # both locks go with the files
