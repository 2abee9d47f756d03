"""`hexbot train`: the command-line arguments -> the training -> the model file, its report and,
if asked, figures, and a summary on stdout.

Thin on purpose, and imported by no library module: only the command line (hexbot.cli, when the
command runs, since this loads torch) and the tests import it.
"""

from __future__ import annotations

import json
from pathlib import Path

from hexbot.errors import HexbotError
from hexbot.gaits.cpg_eval import PeriodicTarget, free_run, write_figures
from hexbot.gaits.cpg_training.export import export_model
from hexbot.gaits.cpg_training.pipeline import train
from hexbot.gaits.cpg_training.reports import TrainingReport
from hexbot.gaits.cpg_training.settings import TrainConfig
from hexbot.gaits.ik_dataset import IkDataset


def cmd_train(args) -> int:
    """`hexbot train`: train phases (a)-(c), write the model, its report and, if asked, the figures."""
    out = Path(args.out)
    if not out.parent.is_dir():
        raise HexbotError(f"--out {out}: no such directory {out.parent}")
    if args.figures is not None and not Path(args.figures).is_dir():
        raise HexbotError(f"--figures {args.figures}: no such directory")
    dataset = IkDataset.load(args.dataset)
    config = TrainConfig()
    body, report = train(dataset, args.seed, config, progress=not getattr(args, "quiet", False))
    export_model(body, dataset, report, out, config)
    out.with_suffix(".json").write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    if args.figures is not None:
        run = free_run(body.freeze(), body.initial_state(), config.eval_windows[0][1])
        write_figures(run, PeriodicTarget.from_signals(dataset.signals), dataset.joint_names, args.figures,
                      window=(config.warmup_periods, config.warmup_periods + 2))
    print(summary(report, out))
    return 0


def summary(report: TrainingReport, out: Path) -> str:
    """A few lines: per-phase figures, and every target missed."""
    lines = [f"{out}: trained in {report.seconds:.0f} s (seed {report.seed})"]
    for phase in report.phases:
        lines.append(f"  {phase.name:<5} {phase.seconds:6.1f} s  window rmse {phase.window_rmse_start:.4f} -> "
                     f"{phase.window_rmse_end:.4f}  free-run rmse {phase.evaluation['rmse']:.4f}")
    missed = [name for name, t in report.targets.items() if not t["met"]]
    lines.append("  all targets met" if not missed else "  targets missed: " + ", ".join(
        f"{name} {report.targets[name]['value']:.4g} > {report.targets[name]['limit']:g}" for name in missed))
    return "\n".join(lines)
