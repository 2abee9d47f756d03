"""The adaptive gait walking: on the servo bus with the wire's timing (what it reads, within what
budget), and on the simulated robot's ground (what it feels against the feet's true contacts, and
a step the IK gait cannot climb)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hexbot.assembly import RunSpec, run
from hexbot.contact import GoalSteps
from hexbot.robot import load_robot

ROBOT = load_robot()
HEXBOT = [sys.executable, "-m", "hexbot"]


def test_on_the_bus_it_reads_the_femurs_it_listens_to_first_and_no_more_than_half_a_cycle_of_them():
    ticks = []
    spec = RunSpec(gait="ik", adaptive=True, backend="fake", wire_time=True, duration=3.0)
    outcome = run(spec, warn=lambda message: None, on_tick=ticks.append)
    report = outcome.report
    assert report.ended == "completed"  # no servo went unheard for the silence bound (a lost reply may, once)
    walking = [t for t in ticks if t.phase == "gait" and t.command is not None]
    assert walking and all(t.contacts is not None for t in walking)
    # The reads a cycle makes whatever they cost: 6 at 50 Hz (RuntimeConfig.reads_per_silence), or
    # fewer where the reads timed at start were slow (a loaded machine); half of them wanted ones.
    least = report.least_reads
    assert 1 <= least <= 6
    femur_ids = GoalSteps(ROBOT).femur_ids
    judged_any = 0
    failed_before: set[int] = set()
    for tick in walking:
        ids = [read.servo_id for read in tick.reads if read.asked_at is None]
        assert len(ids) == len(set(ids))  # each servo once a cycle at most
        # A reply lost the tick before is asked again before anything (a wanted femur or not); a reply
        # lost now takes its place in the order and tells nothing.
        asked_again = int(bool(ids) and ids[0] in failed_before)
        lost = sum(read.failure is not None for read in tick.reads[:len(ids)] if read.asked_at is None)
        failed_before = {read.servo_id for read in tick.reads if read.failure is not None}
        # The legs in their touchdown window were read first this tick, half a cycle's reads at most
        # (one more may come up in the round robin's turn). Where the run found the replies held (a
        # loaded machine can make the fake bus look so) the tick begins with the reply to the last
        # tick's split read: a femur collected so is read this tick, and not asked again.
        collected = {read.servo_id for read in tick.reads if read.asked_at is not None}
        judged = [femur_ids[leg] for leg, felt in enumerate(tick.contacts) if felt is not None]
        first = min(len(judged), max(1, least // 2))
        assert len((set(ids[:first + asked_again + lost]) | collected) & set(judged)) >= first
        judged_any += bool(judged)
    assert judged_any > len(walking) / 4  # the touchdown windows of a tripod: about half the ticks


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    report = tmp_path_factory.mktemp("flat") / "report.json"
    done = subprocess.run([*HEXBOT, "run", "--backend", "sim", "--fast", "--adaptive", "--duration", "6",
                           "--report", str(report)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(report.read_text()), done.stdout


def test_on_flat_ground_its_estimate_is_judged_against_the_feet_and_felt_nearly_every_touchdown(flat):
    summary, stdout = flat
    contact = summary["sim"]["contact"]
    assert contact["touchdowns"] >= 30 and contact["detection_rate"] >= 0.8
    assert contact["latency_ticks_median"] <= 2 and contact["false_per_100_steps"] <= 5
    assert "contact estimate:" in stdout
    assert summary["sim"]["truth"]["falls"] == 0


def test_it_climbs_a_step_the_ik_gait_cannot():
    def course(*gait):
        done = subprocess.run([*HEXBOT, "run", "--backend", "sim", "--fast", "--terrain", "step:0.05", "--duration",
                               "10", *gait], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return done.stdout

    assert "course step:0.05: crossed" in course("--adaptive")
    assert "course step:0.05: stuck" in course()
