"""A trained CPG as a hexbot CPG file (hexbot.gaits.cpg_model's TorchScript format), carrying its
training report and a fingerprint of its output (`output_digest`) that a process loading the
file can check it reproduces."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from hexbot.gaits.cpg import STEPS_PER_PERIOD, CPGNetwork
from hexbot.gaits.cpg_command import SteerableStep
from hexbot.gaits.cpg_model import CpgPolicy, export_cpg
from hexbot.training.ik_dataset import IkDataset
from hexbot.training.ik_grid import CommandGrid
from hexbot.training.reports import TrainingReport
from hexbot.training.settings import TrainConfig
from hexbot.training.steering import CommandPathway


DIGEST_STEPS = 2000
"""Steps from initial_state() whose angles the export fingerprints (`output_digest`)."""


def export_model(body: CPGNetwork, dataset: IkDataset, report: TrainingReport, path: str | Path,
                 config: TrainConfig = TrainConfig(), pathway: CommandPathway | None = None,
                 grid: CommandGrid | None = None) -> None:
    """Write the trained CPG as a hexbot CPG file, the report as its `training_report` metadata:
    the steerable one of `pathway` (phase (d), normalized as `grid`), or without one the body of
    phase (c), which takes no command.

    The metadata also carries the fingerprint of the first DIGEST_STEPS angles this process
    computes, so any later process loading the file can check it reproduces them bit for bit.
    """
    if pathway is not None:
        step, lower, upper = pathway.freeze(), grid.lower, grid.upper
        command = {"command_scale": tuple(float(x) for x in grid.scale), "command_limits": grid.limits}
    else:
        step, lower, upper, command = SteerableStep.fixed(body), dataset.lower, dataset.upper, {}

    def policy(training: dict) -> CpgPolicy:
        return CpgPolicy(step, list(dataset.joint_names), lower, upper, period=dataset.period,
                         warmup_steps=round(config.warmup_periods * STEPS_PER_PERIOD), training_report=training,
                         **command)

    digest = output_digest(policy({}), DIGEST_STEPS)
    export_cpg(policy({**report.to_dict(), "output_digest": {"steps": DIGEST_STEPS, "sha256": digest}}), path)


def digest_command(model) -> torch.Tensor:
    """The command the fingerprint is taken under: the fastest forward walk the model was
    trained on (its command scale on vx), so that it walks; ignored by a model that takes none."""
    scale = getattr(model, "command_scale", None)
    return torch.tensor([[float(scale[0, 0]) if scale is not None else 0.0, 0.0, 0.0]])


@torch.no_grad()
def output_digest(model, steps: int) -> str:
    """SHA-256 of the angles (float32 bytes) of `steps` steps of a CPG model from its
    initial_state(), under `digest_command`."""
    digest = hashlib.sha256()
    state = model.initial_state()
    command = digest_command(model)
    for _ in range(steps):
        state, angles = model(state, command)
        digest.update(angles.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()
