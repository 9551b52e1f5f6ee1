"""The coach and the game AI on every race track: one unrendered lap each, as a Markdown table.

    python -m jaxkart.track_survey --out results/tracks.md [--tracks lighthouse,abyss] [--seed 1234]

Race tracks are told apart from arenas, soccer fields, cutscenes and internal tracks by the
game's own track data (jaxkart.env.race_tracks). Each track runs in its own process (pystk2
starts once per process and the tracks differ in nothing else). The time limit comes from the
track: LIMIT_PER_METRE steps per metre of its lap (the coach and the AI need 0.6-0.9), generous
so that a slow lap is measured, not cut. The environment is the default one (the reference's
rescue rule, which moves nothing in pystk2 0.4.0; no `recover_after`), so a lap here is
driven without help.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from jaxkart import fileio

LIMIT_PER_METRE = 3.0  # steps per metre of the lap (lighthouse: 880 m -> 2640 steps)
CONTROLLERS = ("coach", "coach_drift", "ai")


def survey_track(track: str, seed: int) -> dict:
    """In this process: one lap of each controller on `track` (no rendering)."""
    from jaxkart import actors, rollout
    from jaxkart.env import SuperTuxKartEnv

    out = {"track": track, "seed": seed}
    for name in CONTROLLERS:
        actor = (actors.GameAIActor() if name == "ai"
                 else actors.CoachActor(drift=name == "coach_drift"))
        env = SuperTuxKartEnv(track=track, render=False, max_steps=None,
                              controller=actor.env_controller)
        env.reset(seed=seed)
        out["length"] = env._track_info.length
        env.max_steps = int(LIMIT_PER_METRE * out["length"])
        record = rollout.run_episode(env, actor, seed=seed).record
        out[name] = {k: record[k] for k in ("steps", "finished", "rescues")}
        env.close()
    return out


def run_in_subprocess(track: str, seed: int, timeout: float = 900) -> dict:
    code = ("import json, sys; from jaxkart.track_survey import survey_track; "
            "print('RESULT ' + json.dumps(survey_track(sys.argv[1], int(sys.argv[2]))))")
    try:
        proc = subprocess.run([sys.executable, "-c", code, track, str(seed)],
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"track": track, "error": f"timed out after {timeout:.0f} s"}
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"track": track, "error": tail}
    return json.loads(lines[-1][len("RESULT "):])


def markdown(rows: list[dict]) -> str:
    def cell(r, name):
        c = r[name]
        return f"{c['steps']}{'' if c['finished'] else ' (not finished)'} / {c['rescues']}"

    out = ["| track | lap length (m) | coach: steps / rescues | coach_drift | ai |",
           "|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['track']} | - | error: {r['error']} | | |")
        else:
            out.append(f"| {r['track']} | {r['length']:.0f} | " + " | ".join(
                cell(r, name) for name in CONTROLLERS) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    from jaxkart import env

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", help="write the table here (Markdown) and <out>.json")
    parser.add_argument("--tracks", help="comma-separated (default: every race track)")
    parser.add_argument("--seed", type=int, default=1234)
    args = parser.parse_args(argv)
    known = env.race_tracks()
    tracks = args.tracks.split(",") if args.tracks else known
    unknown = [t for t in tracks if t not in known]
    if unknown:
        print(f"track_survey: error: not race tracks: {', '.join(unknown)}; race tracks: "
              f"{', '.join(known)}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    start = time.monotonic()
    rows = [run_in_subprocess(t, args.seed) for t in tqdm(tracks, unit="track")]
    elapsed = time.monotonic() - start
    table = markdown(rows)
    print(table)
    if args.out:
        header = (f"# The coach and the game AI on every race track\n\n"
                  f"`python -m jaxkart.track_survey --out {args.out}`: one unrendered lap each, "
                  f"race seed {args.seed}, difficulty 0, time limit {LIMIT_PER_METRE:g} steps "
                  "per metre of the lap; steps per lap / rescues counted by the environment "
                  "(stuck moments: pystk2 0.4.0 ignores the rescue action, nothing moves the "
                  f"kart). {len(rows)} tracks in {elapsed:.0f} s.\n\n")
        fileio.write_text(args.out, header + table)
        fileio.write_json(str(args.out) + ".json", rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
