"""The whole training: `train` runs phases (a) to (c) on an IK dataset and reports on them,
`check_targets` holds the figures measured to TARGETS."""

from __future__ import annotations

import time
from dataclasses import asdict

import torch

from hexbot.errors import HexbotError
from hexbot.gaits.cpg import CPGNetwork
from hexbot.gaits.cpg_eval import LEGS, PeriodicTarget
from hexbot.gaits.cpg_training.phases import joint_names, report_member, train_body, train_legs, train_unit
from hexbot.gaits.cpg_training.reports import PhaseReport, Progress, TrainingReport
from hexbot.gaits.cpg_training.settings import TARGETS, TrainConfig
from hexbot.gaits.ik_dataset import IkDataset


def train(dataset: IkDataset, seed: int = 0, config: TrainConfig = TrainConfig(),
          progress: bool = True) -> tuple[CPGNetwork, TrainingReport]:
    """Phases (a) to (c) on an IK dataset: (the kept 18-unit network, its report). Seeded."""
    if tuple(dataset.joint_names) != joint_names():
        raise HexbotError(f"the dataset's joints {dataset.joint_names[:3]}... are not the canonical 18 "
                          f"(legs {', '.join(LEGS)}; coxa, femur, tibia)")
    started = time.monotonic()
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    display = Progress(progress)
    target = PeriodicTarget.from_signals(dataset.signals)
    with _single_thread():
        unit, unit_report = train_unit(config, generator, display)
        legs, legs_report = train_legs(unit, target, config, generator, display)
        body, body_report = train_body(legs, target, config, display)
        report_member(legs_report, body_report.kept)  # (b)'s figures are those of the body's legs
    seconds = time.monotonic() - started
    phases = [unit_report, legs_report, body_report]
    report = TrainingReport(seed, asdict(config), phases, body_report.evaluation,
                            check_targets(phases, seconds), seconds)
    return body, report


class _single_thread:
    """Run with one torch thread: the networks are small, so threads only add synchronization
    (and the machine is shared); restores the previous setting."""

    def __enter__(self):
        self.previous = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.previous)


def check_targets(phases: list[PhaseReport], seconds: float) -> dict:
    """Each target of TARGETS: {"value", "limit", "met"}; the values are the measured ones."""
    unit, legs, body = (p.evaluation for p in phases)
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
    result = {}
    for name, value in values.items():
        group, _, key = name.partition(".")
        limit = TARGETS[group][key] if key else TARGETS[group]
        result[name] = {"value": value, "limit": limit, "met": bool(value <= limit)}
    return result
