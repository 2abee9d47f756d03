"""A trained body as a hexbot CPG file (hexbot.gaits.cpg_model's TorchScript format), carrying its
training report and a fingerprint of its output (`output_digest`) that a process loading the
file can check it reproduces."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from hexbot.gaits.cpg import STEPS_PER_PERIOD, CPGNetwork
from hexbot.gaits.cpg_model import CpgPolicy, export_cpg
from hexbot.gaits.cpg_training.reports import TrainingReport
from hexbot.gaits.cpg_training.settings import TrainConfig
from hexbot.gaits.ik_dataset import IkDataset


DIGEST_STEPS = 2000
"""Steps from initial_state() whose angles the export fingerprints (`output_digest`)."""


def export_model(body: CPGNetwork, dataset: IkDataset, report: TrainingReport, path: str | Path,
                 config: TrainConfig = TrainConfig()) -> None:
    """Write the trained body as a hexbot CPG file, the report as its `training_report` metadata.

    The metadata also carries the fingerprint of the first DIGEST_STEPS angles this process
    computes, so any later process loading the file can check it reproduces them bit for bit.
    """
    def policy(training: dict) -> CpgPolicy:
        return CpgPolicy(body.freeze(0), list(dataset.joint_names), dataset.lower, dataset.upper,
                         period=dataset.period, warmup_steps=round(config.warmup_periods * STEPS_PER_PERIOD),
                         training_report=training)

    digest = output_digest(policy({}), DIGEST_STEPS)
    export_cpg(policy({**report.to_dict(), "output_digest": {"steps": DIGEST_STEPS, "sha256": digest}}), path)


@torch.no_grad()
def output_digest(model, steps: int) -> str:
    """SHA-256 of the angles (float32 bytes) of `steps` steps of a CPG model from its initial_state()."""
    digest = hashlib.sha256()
    state = model.initial_state()
    for _ in range(steps):
        state, angles = model(state)
        digest.update(angles.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()
