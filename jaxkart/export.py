"""Ships a trained model: its best checkpoint's parameters only (Orbax, no optimizer state, no
data-loader state), with its config, as a small directory that every loader reads as a workdir.

    python -m jaxkart.export runs/closed_loop/drift_r1 results/lighthouse/model --name DriftModel_r1
    python evaluate.py --controllers best=dt:results/lighthouse/model,coach_drift,ai --runs 20

The directory holds best/<step>/ (the checkpoint as training wrote it: variables, config,
progress, metrics), config.json (the same config, readable) and model.json (where it came from,
its size). Nothing is pickled. An existing export is replaced only as a whole (written beside
it, then renamed over it).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from jaxkart import fileio

MAX_BYTES = 15 * 1024 * 1024  # what a shipped model may weigh (issue 14)


class ExportError(ValueError):
    """The workdir has no best checkpoint, or the model is too big to ship."""


def best_checkpoint(workdir: Path) -> Path:
    steps = sorted((int(p.name), p) for p in (workdir / "best").glob("*")
                   if p.name.isdigit() and (p / "commit_success.txt").exists())
    if not steps:
        raise ExportError(f"no finished best checkpoint in {workdir}/best: train it first")
    return steps[-1][1]


def directory_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def export(workdir, out, *, name: str | None = None, extra: dict | None = None,
           max_bytes: int = MAX_BYTES) -> dict:
    """Copies `workdir`'s best checkpoint (parameters only) to `out`; returns model.json."""
    from jaxkart import checkpoints  # JAX and orbax: only to check that the copy loads

    workdir, out = Path(workdir), Path(out)
    source = best_checkpoint(workdir)
    size = directory_bytes(source)
    if size > max_bytes:
        raise ExportError(f"{source} holds {size / 2**20:.1f} MB, more than the "
                          f"{max_bytes / 2**20:.0f} MB a shipped model may weigh")
    staging = out.with_name(f".{out.name}.export-tmp")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source, staging / "best" / source.name)
    config, _ = checkpoints.load_for_inference(staging, "best")  # the copy loads, or nothing
    (staging / "config.json").write_text((workdir / "config.json").read_text())
    info = {"name": name or workdir.name, "from_workdir": str(workdir), "step": int(source.name),
            "bytes": size, "task": config.task, **(extra or {})}
    fileio.write_json(staging / "model.json", info)
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging.rename(out)
    return info


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", help="a training workdir (its best checkpoint ships)")
    parser.add_argument("out", help="the model directory to write (replaced as a whole)")
    parser.add_argument("--name", help="the model's name in model.json")
    parser.add_argument("--note", action="append", default=[],
                        help="KEY=VALUE to record in model.json (e.g. the evaluation it won)")
    args = parser.parse_args(argv)
    extra = {}
    for note in args.note:
        key, sep, value = note.partition("=")
        if not sep:
            print(f"export: error: --note wants KEY=VALUE, not {note!r}", file=sys.stderr)
            return 2
        extra[key] = value
    try:
        info = export(args.workdir, args.out, name=args.name, extra=extra)
    except Exception as e:  # noqa: BLE001 (ExportError, CheckpointError: one line)
        print(f"export: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(info, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
