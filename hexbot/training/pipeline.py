"""The whole training: `train` runs phases (a) to (c) on an IK dataset, and (d) on a command grid
if given one, and reports on them; `check_targets` holds the figures measured to TARGETS."""

from __future__ import annotations

import os
from dataclasses import asdict

import torch

from hexbot.errors import HexbotError
from hexbot.gaits.cpg import STEPS_PER_PERIOD, CPGNetwork
from hexbot.training.evaluation import LEGS, PeriodicTarget
from hexbot.training.ik_dataset import IkDataset
from hexbot.training.ik_grid import CommandGrid
from hexbot.training.phases import joint_names, report_member, train_body, train_legs, train_unit
from hexbot.training.reports import PhaseReport, Progress, Stopwatch, TrainingReport
from hexbot.training.settings import TARGETS, TrainConfig
from hexbot.training.steering import CommandPathway, train_steering


def train(dataset: IkDataset, seed: int = 0, config: TrainConfig = TrainConfig(), progress: bool = True,
          grid: CommandGrid | None = None) -> tuple[CPGNetwork, CommandPathway | None, TrainingReport]:
    """Phases (a) to (c) on an IK dataset, then (d) on the grid if given: (the kept 18-unit
    network, its command pathway (None without a grid), the report). Seeded."""
    if tuple(dataset.joint_names) != joint_names():
        raise HexbotError(f"the dataset's joints {dataset.joint_names[:3]}... are not the canonical 18 "
                          f"(legs {', '.join(LEGS)}; coxa, femur, tibia)")
    watch = Stopwatch()
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    display = Progress(progress)
    target = PeriodicTarget.from_signals(dataset.signals)
    with _single_thread():
        unit, unit_report = train_unit(config, generator, display)
        legs, legs_report = train_legs(unit, target, config, generator, display)
        body, body_report = train_body(legs, target, config, display)
        report_member(legs_report, body_report.kept)  # (b)'s figures are those of the body's legs
        phases = [unit_report, legs_report, body_report]
        pathway = None
        if grid is not None:
            _check_grid(grid, dataset)
            shift = round(body_report.evaluation["windows"][0]["shift"] * STEPS_PER_PERIOD) % STEPS_PER_PERIOD
            pathway, command_report = train_steering(body, grid, shift, config.steering, display)
            phases.append(command_report)
    seconds = watch.seconds
    evaluation = phases[-1].evaluation
    report = TrainingReport(seed, asdict(config), phases, evaluation, check_targets(phases, seconds), seconds,
                            watch.cpu_seconds, arithmetic())
    return body, pathway, report


def arithmetic() -> dict:
    """What a training's float arithmetic depends on besides its code and data: torch, the
    instruction set ATen's kernels were dispatched to (ATEN_CPU_CAPABILITY sets it) and MKL's
    setting. The same code and data give the same model bit for bit only under the same ones
    (tools/regenerate_cpg_model.py trains again under them)."""
    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "mkl_enable_instructions": os.environ.get("MKL_ENABLE_INSTRUCTIONS")}


def _check_grid(grid: CommandGrid, dataset: IkDataset) -> None:
    if tuple(grid.joint_names) != tuple(dataset.joint_names) or abs(grid.period - dataset.period) > 1e-9:
        raise HexbotError(f"the command grid ({grid.period:g} s period) is not of the dataset's gait "
                          f"({dataset.period:g} s): record both with the same hexbot and robot")


class _single_thread:
    """Run with one torch thread: the networks are small, so threads only add synchronization
    (and the machine is shared); restores the previous setting."""

    def __enter__(self):
        self.previous = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.previous)


def check_targets(phases: list[PhaseReport], seconds: float) -> dict:
    """Each target of TARGETS: {"value", "limit", "met"}; the values are the measured ones (the
    command targets only when phase (d) ran)."""
    unit, legs, body = (p.evaluation for p in phases[:3])
    values = {
        "unit.rmse": unit["rmse"],
        "unit.frequency_error": abs(unit["frequency_error"]),
        "unit.amplitude_drift": unit["amplitude_drift"],
        "legs.leg_rmse": max(legs["leg_rmse"]),
        "legs.unit_period_spread": legs["legs"][0]["unit_period_spread"],
        "body.rmse_early": body["windows"][0]["rmse"],
        "body.rmse_late": body["windows"][-1]["rmse"],
        "body.frequency_error": abs(body["frequency_error"]),
        "body.amplitude_drift": body["amplitude_drift"],
        "body.tripod_phase_error": body["tripod_phase_error"],
        "body.unit_period_spread": body["unit_period_spread"],
        "pipeline_seconds": seconds,
    }
    if len(phases) > 3:
        judged = [phases[3].evaluation[name]["worst"] for name in ("held_out", "lifts") if name in phases[3].evaluation]
        values.update({f"command.{name}": max(worst[name] for worst in judged) for name in TARGETS["command"]})
    result = {}
    for name, value in values.items():
        group, _, key = name.partition(".")
        limit = TARGETS[group][key] if key else TARGETS[group]
        result[name] = {"value": value, "limit": limit, "met": bool(value <= limit)}
    return result
