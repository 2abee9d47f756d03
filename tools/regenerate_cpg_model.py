"""Regenerate the shipped CPG model the way README.md says it was made, and compare the two.

In a temporary directory (or --keep DIR), with the hexbot of this checkout:

    hexbot record-ik --out ik.npz
    hexbot record-ik --grid --out grid.npz
    hexbot train --dataset ik.npz --grid grid.npz --out cpg.pt --seed 2

then the new cpg.pt against the shipped hexbot/gaits/cpg_default.pt (or --model FILE.pt).

The file bytes are not the thing to compare: a TorchScript file is a zip archive whose top folder
is named after the file, whose code carries the absolute path of the source it was compiled from
(the debug_pkl entries), and whose training report holds the wall time of each phase. So two
trainings that give the same network give different bytes. The script compares what the model
is and does instead:

- parameters: SHA-256 of the model's tensors (name, dtype, shape, bytes, in name order) and of
  the metadata the runtime reads (format, version, joint_names, dt, steps_per_second, period,
  warmup_steps, command_axes, command_limits, lifts);
- outputs: SHA-256 of the joint angles of the first DIGEST_STEPS steps from initial_state(),
  computed here (hexbot.training.export.output_digest, the same fingerprint the training process
  stores in the file's training report as output_digest).

It prints both digests of both files, which archive entries differ in bytes (for information),
each training phase's free-run RMSE and the targets missed by either model (so that a model that
is not the same can still be seen to be as good), and exits 0 when parameters and outputs match,
1 otherwise. 6.6 minutes on two cores at a load average of 1.4 (the training takes 5 to 10 with
other jobs beside it).

The same commands give the same model only where the arithmetic is the same, and two settings of
the machine decide it:

- the instruction set ATen's own kernels (sums, element-wise operations) are dispatched to,
  which ATEN_CPU_CAPABILITY sets (default, avx2, avx512): under each the training's last bits
  differ, and the runs part from the first phase on. The training report records the one it
  ran with (`arithmetic`), and the script trains under the model's (--cpu-capability to choose
  another). The shipped model's report predates that record; on an AVX-512 machine its training
  is reproduced with --cpu-capability avx2 but for the readout: its units to the bit, every
  figure of its report to the digits shown, its readout within 3.7e-3 in a coefficient (the
  shipped one was fitted on free runs of the format 3 step, which rounds otherwise than the
  format 4 step a training fits on now), so both digests differ all the same. With the format
  3 step, the training reproduced the format 3 file's outputs to the bit;
- the kernels MKL picks for small matrix products, which MKL_ENABLE_INSTRUCTIONS sets: on the
  AVX-512 machine this script was first run on, the shipped model's outputs were the ones its
  training process stored only with SSE4_2 (on the one of the figures above, with MKL's own
  choice). So before training, the script looks for the setting (none, AVX512, AVX2, SSE4_2)
  under which this machine computes the stored output digest of the model it compares with, and
  trains and compares under it; --as-is skips that search.

    python tools/regenerate_cpg_model.py [--keep DIR] [--model hexbot/gaits/cpg_default.pt] [--as-is]
                                         [--cpu-capability default|avx2|avx512]

Run by hand; not a test.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "hexbot" / "gaits" / "cpg_default.pt"
SEED = 2
METADATA = ("format", "version", "joint_names", "dt", "steps_per_second", "period", "warmup_steps", "command_axes",
            "command_limits", "lifts")
MKL_SETTINGS = (None, "AVX512", "AVX2", "SSE4_2")  # None: MKL's own choice for this CPU
DIGEST_CODE = """
import json, sys, torch
from hexbot.training.export import DIGEST_STEPS, output_digest
torch.set_num_threads(1)
model = torch.jit.load(sys.argv[1], map_location="cpu")
stored = json.loads(model.training_report).get("output_digest", {})
print(json.dumps({"stored": stored.get("sha256") if stored.get("steps") == DIGEST_STEPS else None,
                  "here": output_digest(model, DIGEST_STEPS)}))
"""


def trained_capability(model: Path) -> str | None:
    """The ATen CPU capability the model's training report says it ran with, or None."""
    code = ("import json, sys, torch; report = json.loads(torch.jit.load(sys.argv[1]).training_report); "
            "print((report.get('arithmetic') or {}).get('cpu_capability') or '')")
    result = subprocess.run([sys.executable, "-c", code, str(model)], env=child_env(None), capture_output=True,
                            text=True)
    found = result.stdout.strip().splitlines()[-1:] if result.returncode == 0 else []
    return found[0].lower() if found and found[0] else None


def child_env(mkl: str | None) -> dict:
    """This process's environment with this checkout first on the path and MKL's setting."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(ROOT), env.get("PYTHONPATH"))))
    env.pop("MKL_ENABLE_INSTRUCTIONS", None)
    if mkl is not None:
        env["MKL_ENABLE_INSTRUCTIONS"] = mkl
    return env


def find_arithmetic(model: Path) -> str | None:
    """The MKL setting under which this machine computes the model's stored output digest."""
    seen = {}
    for mkl in MKL_SETTINGS:
        result = subprocess.run([sys.executable, "-c", DIGEST_CODE, str(model)], env=child_env(mkl),
                                capture_output=True, text=True)
        if result.returncode != 0:
            continue
        digests = json.loads(result.stdout.strip().splitlines()[-1])
        if digests["stored"] is None:
            print(f"{model} stores no output digest: training with MKL's own choice", flush=True)
            return None
        seen[mkl or "MKL's own choice"] = digests["here"]
        if digests["here"] == digests["stored"]:
            setting = f"MKL_ENABLE_INSTRUCTIONS={mkl}" if mkl else "MKL's own choice of kernels"
            print(f"{model}: its stored outputs {digests['stored'][:16]}... are computed here with {setting}; "
                  f"training and comparing with it", flush=True)
            return mkl
    print(f"{model}: no MKL setting here computes its stored outputs {digests['stored'][:16]}... "
          f"({', '.join(f'{k}: {v[:16]}...' for k, v in seen.items())}): it was made where the arithmetic "
          "differs, so a model trained here cannot match it bit for bit; training with MKL's own choice", flush=True)
    return None


def hexbot(args: list[str], cwd: Path) -> None:
    """Run a hexbot command of this checkout in cwd, its output going to ours; stop on failure."""
    env = child_env(os.environ.get("MKL_ENABLE_INSTRUCTIONS"))
    command = [sys.executable, "-m", "hexbot", *args]
    print("$ hexbot " + " ".join(args), flush=True)
    started = time.monotonic()
    result = subprocess.run(command, cwd=cwd, env=env)
    if result.returncode != 0:
        sys.exit(f"hexbot {args[0]} failed (exit {result.returncode})")
    print(f"  ({time.monotonic() - started:.0f} s)", flush=True)


def parameter_digest(model) -> str:
    """SHA-256 of the model's tensors and of the metadata the runtime reads; not of the readout a
    step keeps at its last settled drive (`settled_*`, hexbot.gaits.cpg_command), which is what
    it last ran, not what it is."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        if ".settled_" in name:
            continue
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name} {tensor.dtype} {tuple(tensor.shape)}\n".encode())
        digest.update(tensor.numpy().tobytes())
    for name in METADATA:
        digest.update(f"{name}={getattr(model, name, None)!r}\n".encode())
    return digest.hexdigest()


def archive_entries(path: Path) -> dict[str, bytes]:
    """The archive's entries by name below its top folder (which is named after the file)."""
    with zipfile.ZipFile(path) as archive:
        return {name.partition("/")[2]: archive.read(name) for name in archive.namelist()}


def describe(path: Path) -> dict:
    import torch

    from hexbot.training.export import DIGEST_STEPS, output_digest

    torch.set_num_threads(1)  # as the export computed its fingerprint
    model = torch.jit.load(str(path), map_location="cpu")
    stored = json.loads(model.training_report).get("output_digest", {})
    return {
        "path": path,
        "file": hashlib.sha256(path.read_bytes()).hexdigest(),
        "parameters": parameter_digest(model),
        "outputs": output_digest(model, DIGEST_STEPS),
        "stored": stored.get("sha256") if stored.get("steps") == DIGEST_STEPS else None,
        "seconds": json.loads(model.training_report).get("seconds"),
    }


def training(old: Path, new: Path) -> None:
    """Each phase's free-run RMSE in both training reports, and the targets either missed."""
    import torch

    reports = [json.loads(torch.jit.load(str(path), map_location="cpu").training_report) for path in (old, new)]
    phases = zip(*(report.get("phases", []) for report in reports))
    print("free-run rmse by phase, shipped / regenerated: " + ", ".join(
        f"{a['name']} {a['evaluation']['rmse']:.4f} / {b['evaluation']['rmse']:.4f}" for a, b in phases))
    for label, report in zip(("shipped", "regenerated"), reports):
        missed = [name for name, target in report.get("targets", {}).items() if not target["met"]]
        print(f"{label} model: {'every target met' if not missed else 'targets missed: ' + ', '.join(missed)}")


def compare(new: Path, old: Path) -> bool:
    from hexbot.training.export import DIGEST_STEPS

    a, b = describe(old), describe(new)
    print()
    for label, d in (("shipped", a), ("regenerated", b)):
        trained = f", trained in {d['seconds']:.0f} s" if d["seconds"] is not None else ""
        print(f"{label:>11}: {d['path']}{trained}")
        print(f"{'':>11}  parameters {d['parameters']}")
        print(f"{'':>11}  outputs    {d['outputs']} ({DIGEST_STEPS} steps; stored at training: "
              f"{'the same' if d['stored'] == d['outputs'] else d['stored'] or 'none'})")
        print(f"{'':>11}  file bytes {d['file']}")
    old_entries, new_entries = archive_entries(old), archive_entries(new)
    differing = sorted(name for name in old_entries.keys() | new_entries.keys()
                       if old_entries.get(name) != new_entries.get(name))
    print(f"archive entries whose bytes differ: {', '.join(differing) if differing else 'none'}")
    training(old, new)
    parameters, outputs = a["parameters"] == b["parameters"], a["outputs"] == b["outputs"]
    print(f"parameters {'match' if parameters else 'DIFFER'}, outputs {'match' if outputs else 'DIFFER'}: "
          f"{'the shipped model is reproduced' if parameters and outputs else 'NOT reproduced'}")
    return parameters and outputs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="regenerate into DIR and keep ik.npz, cpg.pt and cpg.json there")
    parser.add_argument("--model", type=Path, default=SHIPPED,
                        help="the model to compare with (default: the shipped hexbot/gaits/cpg_default.pt)")
    parser.add_argument("--as-is", action="store_true",
                        help="train with MKL_ENABLE_INSTRUCTIONS as it is, without looking for the model's arithmetic")
    parser.add_argument("--cpu-capability", choices=("default", "avx2", "avx512"),
                        help="the instruction set ATen's kernels use in training (ATEN_CPU_CAPABILITY); "
                        "default: the one the model's training report names, else ATen's own choice")
    args = parser.parse_args()
    if not args.model.is_file():
        sys.exit(f"--model {args.model}: no such file")
    sys.path.insert(0, str(ROOT))  # this checkout's hexbot, as the commands run it
    capability = args.cpu_capability or trained_capability(args.model.resolve())
    if capability is not None:  # before torch is imported here, which reads it as it loads
        os.environ["ATEN_CPU_CAPABILITY"] = capability
    if not args.as_is:
        # Before torch is imported here: MKL reads the setting when it loads.
        mkl = find_arithmetic(args.model.resolve())
        os.environ.pop("MKL_ENABLE_INSTRUCTIONS", None)
        if mkl is not None:
            os.environ["MKL_ENABLE_INSTRUCTIONS"] = mkl
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        return run(args.keep.resolve(), args.model)
    with tempfile.TemporaryDirectory(prefix="hexbot-regenerate-") as folder:
        return run(Path(folder), args.model)


def run(folder: Path, model: Path) -> int:
    mkl, capability = os.environ.get("MKL_ENABLE_INSTRUCTIONS"), os.environ.get("ATEN_CPU_CAPABILITY")
    print(f"regenerating in {folder}, with {f'MKL_ENABLE_INSTRUCTIONS={mkl}' if mkl else 'MKL_ENABLE_INSTRUCTIONS unset'}"
          f" and {f'ATEN_CPU_CAPABILITY={capability}' if capability else 'ATEN_CPU_CAPABILITY unset'}", flush=True)
    hexbot(["record-ik", "--out", "ik.npz"], folder)
    hexbot(["record-ik", "--grid", "--out", "grid.npz"], folder)
    hexbot(["train", "--dataset", "ik.npz", "--grid", "grid.npz", "--out", "cpg.pt", "--seed", str(SEED)], folder)
    return 0 if compare(folder / "cpg.pt", model.resolve()) else 1


if __name__ == "__main__":
    sys.exit(main())
