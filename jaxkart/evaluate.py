"""Evaluation of controllers on the paper's protocol: tables, plots, videos; resumable.

    python evaluate.py --controllers coach,coach_drift,ai,full=dt:runs/full@best --out eval/

`evaluate` checks its arguments, the controllers and the output directory, plays the missing
runs and writes the report. The parts live in jaxkart/evaluation/: `protocol` (the protocol,
the controllers and their specs), `checks` (before anything runs), `episodes` (the run
records and the run loop), `report` (statistics, tables, plots).

The output directory holds::

    evaluation.json           the protocol and the controllers' specs (a rerun must match)
    runs/<controller>/run_0000.json, ..., unperturbed.json   one finished run each (atomic)
    runs.csv, summary.json, results.md, median_steps.png, median_return.png
    videos/<controller>.mp4   with --video: run 0 of each controller

Rerunning the same command runs only the missing runs (finished ones are kept as they are) and
rebuilds the summary from all finished runs. A different protocol is refused.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from jaxkart import fileio
from jaxkart.evaluation.checks import check_controllers, check_track
from jaxkart.evaluation.episodes import (
    PROTOCOL_FILE,
    check_out_dir,
    plan_jobs,
    read_record,
    remove_partial_files,
    run_jobs,
    run_path,
    video_path,
)
from jaxkart.evaluation.protocol import (
    DIFFICULTIES,
    EvaluationError,
    Protocol,
    parse_controllers,
    time_limit,
)
from jaxkart.evaluation.report import write_results
from jaxkart.workers import MAX_ATTEMPTS


def evaluate(controllers, out, *, runs: int = 20, track: str = "lighthouse",
             max_steps: int | None = None, target_return: float = 500.0, perturb: bool = True,
             perturb_max_steps: int = 15, base_seed: int = 1234, laps: int = 1,
             difficulty: int = 0, workers: int = 0, video: str | None = None,
             quiet: bool = False, shard: tuple[int, int] = (0, 1)) -> dict:
    """Evaluates `controllers` (strings as on the command line, or ControllerSpecs) on the
    protocol and writes the results to `out`; returns the summary (see `write_results`).

    Resumable: finished runs in `out` are kept and not rerun. Raises EvaluationError (nothing
    written) for an unknown controller or track, a bad checkpoint, or a different protocol.
    max_steps: the time limit; None: the track's (`protocol.time_limit`: 850 on lighthouse).
    video: None, "mp4" or "gif" (run 0 of each controller).
    shard (i, n): play only this machine's share of the runs (run k of controller c, the
    unperturbed lap counting as run `runs`, belongs to shard (c * (runs + 1) + k) % n), so n
    machines sharing `out` fill it together; whichever shard finds every run there writes
    the report (a rerun without a shard plays nothing new and writes it too).
    """
    from tqdm import tqdm

    if runs < 1:
        raise EvaluationError(f"--runs must be at least 1, not {runs}")
    if (max_steps is not None and max_steps < 1) or perturb_max_steps < 1:
        raise EvaluationError("--max_steps and --perturb_max_steps must be at least 1")
    if video not in (None, "mp4", "gif"):
        raise EvaluationError(f"video format must be mp4 or gif, not {video!r}")
    if int(laps) < 1:
        raise EvaluationError(f"--laps must be at least 1, not {laps}")
    if int(difficulty) not in DIFFICULTIES:
        raise EvaluationError(f"--difficulty must be one of {', '.join(map(str, DIFFICULTIES))} "
                              f"(the game's race difficulties), not {difficulty}")
    if int(workers) < 0:
        raise EvaluationError(f"--workers must be 0 (one per core) or more, not {workers}")
    if int(base_seed) < 0:
        raise EvaluationError(f"--base_seed must be 0 or more, not {base_seed}")
    index, count = shard
    if not 0 <= int(index) < int(count):
        raise EvaluationError(f"--shard must be i/n with 0 <= i < n, not {index}/{count}")
    if not math.isfinite(float(target_return)):
        raise EvaluationError(f"--target_return must be a finite number, not {target_return}")
    specs = parse_controllers(controllers)
    check_track(track)
    length = None  # metres of one lap, read from the game where something needs it
    if max_steps is None or any(s.target_per_metre is not None for s in specs):
        from jaxkart.collect import track_length

        length = track_length(track)
    if max_steps is None:
        max_steps = time_limit(length, laps)
    specs = [dataclasses.replace(s, target_return=round(s.target_per_metre * length * int(laps),
                                                        1))
             if s.target_per_metre is not None else s for s in specs]
    protocol = Protocol(track=track, laps=int(laps), difficulty=int(difficulty),
                        max_steps=int(max_steps), target_return=float(target_return),
                        perturb=bool(perturb), perturb_max_steps=int(perturb_max_steps),
                        base_seed=int(base_seed))
    out = Path(out)
    specs = check_controllers(specs, protocol)
    record = check_out_dir(out, protocol, specs)

    # --- everything checked: from here on the output directory is written ---------------------
    out.mkdir(parents=True, exist_ok=True)
    fileio.write_json(out / PROTOCOL_FILE, record)
    # A shard removes only its own runs' partial files: other shards may be writing theirs.
    removed = remove_partial_files(out) if count == 1 else []
    jobs = plan_jobs(out, specs, protocol, runs, video)
    total = len(specs) * (runs + (1 if protocol.perturb else 0))
    if count > 1:
        position = {spec.name: i for i, spec in enumerate(specs)}
        jobs = [job for job in jobs if (position[job.controller.name] * (runs + 1)
                                        + (runs if job.run is None else job.run)) % count == index]
        total = sum(1 for c in range(len(specs))
                    for k in range(runs + (1 if protocol.perturb else 0))
                    if (c * (runs + 1) + k) % count == index)
        for job in jobs:
            for path in filter(None, (job.record_path, job.video_path)):
                removed += fileio.remove_temporaries(Path(path).parent, stem=Path(path).stem)
    extra = sum(job.record_path is None for job in jobs)
    workers = int(workers) or os.cpu_count() or 1
    log = (lambda *a: None) if quiet else (lambda msg: print(msg, flush=True))
    log(f"evaluate: {len(specs)} controller(s) x {runs} runs"
        + (" + the unperturbed lap" if protocol.perturb else "") + f" in {out}"
        + (f" (shard {index}/{count}: {total} of them)" if count > 1 else "") + ": "
        f"{total - (len(jobs) - extra)} done, {len(jobs) - extra} to run"
        + (f" (+{extra} video replays)" if extra else "")
        + f" on up to {workers} worker(s)" + (f"; removed {len(removed)} partial files"
                                              if removed else ""))
    start = time.monotonic()
    bar = tqdm(total=total + extra, initial=total - (len(jobs) - extra), unit="run",
               dynamic_ncols=True, disable=True if quiet else None, file=sys.stderr)
    try:
        failed = run_jobs(jobs, protocol, workers, bar) if jobs else []
    except KeyboardInterrupt:
        bar.close()
        print("evaluate: interrupted; finished runs are kept: rerun the same command to "
              "continue", file=sys.stderr, flush=True)
        os._exit(130)  # the workers die with this process (parent-death signal)
    finally:
        bar.close()
    if failed:
        raise EvaluationError(f"{', '.join(failed)} failed {MAX_ATTEMPTS} times; see the "
                              "messages above, then rerun the same command")

    # --- the summary, from every finished run ---------------------------------------------------
    records, unperturbed, videos = [], [], {}
    for spec in specs:
        records += [read_record(run_path(out, spec, run)) for run in range(runs)]
        unperturbed.append(read_record(run_path(out, spec, None if protocol.perturb else 0)))
        video_file = video_path(out, spec, video) if video else None
        if video_file is not None and video_file.exists():
            videos[spec.name] = str(video_file)
    missing = sum(r is None for r in records + unperturbed)
    if missing and count > 1:
        log(f"evaluate: shard {index}/{count} is done; {missing} run(s) of the other shards are "
            f"not in {out} yet: the last shard to finish writes the report (or rerun without "
            f"--shard once they are)")
        return {"shard": [index, count], "missing": missing}
    if missing:
        raise EvaluationError(f"some runs are missing in {out}; rerun the same command")
    summary = write_results(out, records, unperturbed, protocol, runs,
                            controllers={s.name: s.describe() for s in specs}, videos=videos)
    summary["seconds"] = round(time.monotonic() - start, 1)
    log("")
    log(summary["markdown"])
    log(f"evaluate: wrote {out / 'results.md'}, runs.csv, summary.json, median_steps.png, "
        f"median_return.png" + (f", {len(videos)} video(s)" if videos else "")
        + f" ({summary['seconds']} s)")
    return summary
