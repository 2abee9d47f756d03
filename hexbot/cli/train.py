"""The CPG's learning commands: `hexbot record-ik` (the IK gait as a training set) and `hexbot train`.

torch is imported by `train` only, when it runs.
"""

from __future__ import annotations

import json
from pathlib import Path

from hexbot.cli.options import EXIT_OK, add_robot, check_parent, robot_file


def register(commands) -> None:
    record = commands.add_parser("record-ik", help="record the IK gait's joint signals as a CPG training set",
                                 description="Record 5 cycles of the IK tripod gait at 2350 points, normalize "
                                 "each joint to [0, 1], smooth with a Gaussian, downsample by 3, and save "
                                 "them with the per-joint ranges (an .npz file).")
    record.add_argument("--out", type=Path, required=True, help="dataset file to write (.npz)")
    record.add_argument("--grid", action="store_true",
                        help="record the gait at a grid of commands and the transitions between them instead, "
                        "the steerable CPG's training set for 'hexbot train --grid' (about 3 minutes)")
    add_robot(record)
    record.set_defaults(handler=cmd_record_ik)

    train = commands.add_parser("train", help="learn a CPG from an IK dataset and export it (TorchScript)",
                                description="Train the CPG in three inductive phases (one unit, six legs, "
                                "the whole robot) to imitate the IK gait, and with --grid a fourth (the command, "
                                "through the readout), write the model and its training "
                                "report (.json next to it), and, if asked, figures.")
    train.add_argument("--dataset", type=Path, required=True, help="IK dataset from 'hexbot record-ik' (.npz)")
    train.add_argument("--grid", type=Path, help="command grid from 'hexbot record-ik --grid' (.npz): also learn "
                       "to follow commands (phase d), so the model can be steered; without it the model walks "
                       "the one gait of --dataset")
    train.add_argument("--out", type=Path, required=True, help="CPG model file to write (.pt)")
    train.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    train.add_argument("--figures", type=Path, help="directory for the figures (PNG; needs matplotlib)")
    train.add_argument("--quiet", action="store_true", help="no progress display")
    train.set_defaults(handler=cmd_train)


def cmd_record_ik(args) -> int:
    from hexbot.config import load_config
    from hexbot.training.ik_dataset import record_ik
    from hexbot.robot import load_robot

    robot = load_robot(robot_file(args.robot, load_config()))
    check_parent("--out", args.out)
    if args.grid:
        from hexbot.training.ik_grid import record_grid

        grid = record_grid(robot)
        grid.save(args.out)
        lifts = grid.lifts.held_out
        print(f"{args.out}: {int(grid.trained.sum())} commands to train on, {int(grid.held_out.sum())} held out, "
              f"{grid.signals.shape[1]} samples each, and a walk through them of {len(grid.transition_signals)} "
              f"samples; {int((~lifts).sum())} lower swings on the stride limit to train on, {int(lifts.sum())} held "
              f"out; {grid.limits.line()}")
        return EXIT_OK
    dataset = record_ik(robot)
    dataset.save(args.out)
    print(f"{args.out}: {dataset.signals.shape[0]} samples of {dataset.signals.shape[1]} joints, "
          f"{dataset.sample_dt * 1e3:g} ms apart, {dataset.samples_per_period:.1f} a gait period")
    return EXIT_OK


def cmd_train(args) -> int:
    """`hexbot train`: train phases (a)-(c) (and (d) with --grid), write the model, its report and,
    if asked, the figures (of the body at the dataset's command)."""
    from hexbot.errors import HexbotError
    from hexbot.training.evaluation import PeriodicTarget, free_run, write_figures
    from hexbot.training.export import export_model
    from hexbot.training.pipeline import train
    from hexbot.training.settings import TrainConfig
    from hexbot.training.ik_dataset import IkDataset

    out = Path(args.out)
    check_parent("--out", out)
    if args.figures is not None and not Path(args.figures).is_dir():
        raise HexbotError(f"--figures {args.figures}: no such directory")
    dataset = IkDataset.load(args.dataset)
    grid = None
    if args.grid is not None:
        from hexbot.training.ik_grid import CommandGrid

        grid = CommandGrid.load(args.grid)
    config = TrainConfig()
    body, pathway, report = train(dataset, args.seed, config, progress=not args.quiet, grid=grid)
    export_model(body, dataset, report, out, config, pathway, grid)
    out.with_suffix(".json").write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    if args.figures is not None:
        run = free_run(body.freeze(), body.initial_state(), config.eval_windows[0][1], body.n_units)
        write_figures(run, PeriodicTarget.from_signals(dataset.signals), dataset.joint_names, args.figures,
                      window=(config.warmup_periods, config.warmup_periods + 2))
    print(_summary(report, out))
    return EXIT_OK


def _summary(report, out: Path) -> str:
    """A few lines: per-phase figures, and every target missed."""
    lines = [f"{out}: trained in {report.seconds:.0f} s, {report.cpu_seconds:.0f} s of CPU (seed {report.seed})"]
    for phase in report.phases:
        lines.append(f"  {phase.name:<7} {phase.seconds:6.1f} s (cpu {phase.cpu_seconds:6.1f} s)  window rmse "
                     f"{phase.window_rmse_start:.4f} -> {phase.window_rmse_end:.4f}  free-run rmse "
                     f"{phase.evaluation['rmse']:.4f}")
    missed = [name for name, t in report.targets.items() if not t["met"]]
    lines.append("  all targets met" if not missed else "  targets missed: " + ", ".join(
        f"{name} {report.targets[name]['value']:.4g} > {report.targets[name]['limit']:g}" for name in missed))
    return "\n".join(lines)
