"""The multi-track report over per-track evaluations, and the track split of its config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from jaxkart import experiment, track_report

ROOT = Path(__file__).resolve().parents[1]


def _summary(track, medians, finish=None, limit=850, runs=20, base_seed=1234):
    finish = finish or {}
    return {"protocol": {"track": track, "max_steps": limit, "base_seed": base_seed},
            "table": [{"controller": name, "runs": runs, "steps": {"median": m},
                       "finish_rate": finish.get(name, 1.0)} for name, m in medians.items()]}


def test_the_report_tables_every_track_against_the_ai(tmp_path):
    evals = tmp_path / "eval"
    for track, medians, finish in (
            ("lighthouse", {"coach": 608, "ai": 660}, None),
            ("abyss", {"coach": 906, "ai": 1000, "dt": 950}, {"dt": 0.9}),
            ("zengarden", {"coach": 489, "ai": 588}, None)):
        (evals / track).mkdir(parents=True)
        (evals / track / "summary.json").write_text(json.dumps(_summary(track, medians, finish)))
    assert track_report.main(["--evals", str(evals), "--out", str(tmp_path / "out"),
                              "--train", "lighthouse,zengarden"]) == 0
    text = (tmp_path / "out" / "results.md").read_text()
    lines = [x for x in text.splitlines() if x.startswith("| ") and "split" not in x]
    # Training tracks first, then the held-out ones; a controller missing on a track is "-".
    assert [x.split(" | ")[0][2:] for x in lines] == ["lighthouse", "zengarden", "abyss"]
    assert lines[0].endswith("| 608 / 1.00 (0.921) | 660 / 1.00 | - |")
    assert "950 / 0.90 (0.950)" in lines[2]
    assert "- dt: every run finished on 0 of 1 tracks (not on abyss)" in text
    assert "(20 runs a controller, race seeds 1234+;" in text
    assert (tmp_path / "out" / "median_steps.png").stat().st_size > 5000
    rows = json.loads((tmp_path / "out" / "results.json").read_text())["rows"]
    assert {(r["track"], r["split"]) for r in rows} >= {("abyss", "held out"),
                                                         ("zengarden", "train")}
    with pytest.raises(SystemExit, match="no <track>/summary.json"):
        track_report.main(["--evals", str(tmp_path / "out"), "--out", str(tmp_path / "x")])


def _round_seeds(config):
    return {config.get_config(f"{t}_{n}").base_seed + i for t in config.TRACKS
            for n in range(1, len(config.ROUNDS) + 1)
            for i in range(sum(k for _, k in config.PLAN.groups))}


def test_quick_dagger_trains_its_base_from_the_shipped_dt_on_the_30_lap_stores():
    from configs.tracks import collect, five_dagger, multitrack, quick_dagger

    stages = experiment.load_stages("configs/tracks/quick_dagger.py")
    names = [s["name"] for s in stages]
    base = stages[names.index("b0")]
    stores = [collect.store(t) for t in quick_dagger.TRACKS]  # collect.py's 30-lap stores
    assert f"--config.data.store={','.join(stores)}" in base["args"]
    assert f"--config.init_from={multitrack.SHIPPED}" in base["args"]
    # every model is exported as soon as it is trained, and read from there; a training whose
    # export exists is done (committed exports carry the plan over to a new machine)
    assert base["workdir"] == f"{quick_dagger.R}/b0"
    assert base["skip_if"] == f"{quick_dagger.workdir(0)}/model.json"
    for n, (name, _) in [(0, ("b0", 0)), *enumerate(quick_dagger.ROUNDS, 1)]:
        train, export = stages[names.index(name)], stages[names.index(name) + 1]
        model = quick_dagger.PLAN.model(n)
        assert model.startswith(quick_dagger.EXPORTS + "/") and model != train["workdir"]
        assert export["module"] == "jaxkart.export" and export["args"][:2] == [train["workdir"],
                                                                               model]
        assert train["skip_if"] == export["skip_if"] == f"{model}/model.json"
        assert set(quick_dagger.TRAIN_ARGS) <= set(train["args"])
        if n:
            assert f"dt:{quick_dagger.PLAN.model(n - 1)}" == quick_dagger.get_config(
                f"zengarden_{n}").schedule[0]["learner"]
    assert not any("upweight" in a for a in base["args"])
    assert max(names.index(f"collect_{t}") for t in quick_dagger.TRACKS) < names.index("b0")
    assert [stages[names.index(f"collect_{t}")]["config"] for t in quick_dagger.TRACKS] == [
        f"configs/tracks/collect.py:{t}" for t in quick_dagger.TRACKS]
    # its rounds' race seeds are none of five_dagger's (both plans' stores can sit side by side)
    assert not _round_seeds(quick_dagger) & _round_seeds(five_dagger)
    assert quick_dagger.PLAN.data != five_dagger.PLAN.data


def test_ten_dagger_trains_on_every_training_track_and_on_quick_daggers_rounds():
    from configs.tracks import collect, five_dagger, quick_dagger, split, ten_dagger

    stages = experiment.load_stages("configs/tracks/ten_dagger.py")
    names = [s["name"] for s in stages]
    assert ten_dagger.TRACKS == split.TRAIN and len(split.TRAIN) <= 10 and len(split.HELD_OUT) >= 8
    # its base: quick_dagger's START_ROUND model on the ten tracks' 30 coach laps and on every
    # quick_dagger round's laps, those upweighted as in quick_dagger
    prior = [quick_dagger.store(t, n) for n in range(1, len(quick_dagger.ROUNDS) + 1)
             for t in quick_dagger.TRACKS]
    assert list(ten_dagger.PLAN.prior_rounds) == prior
    base = stages[names.index("t0")]["args"]
    coach = [collect.store(t) for t in split.TRAIN]
    assert f"--config.data.store={','.join(coach + prior)}" in base
    assert f"--config.data.upweight_stores={','.join(prior)}" in base
    assert f"--config.init_from={quick_dagger.PLAN.model(ten_dagger.START_ROUND)}" in base
    assert stages[names.index("t0")]["skip_if"] == f"{ten_dagger.PLAN.start}/model.json"
    # every store it reads is collected by an earlier stage (quick_dagger's, then the five new
    # tracks'), and quick_dagger's trainings come with it, done where their exports exist
    collected = {s["config"].split(":")[1] for s in stages[:names.index("t0")]
                 if s["run"] == "collect"}
    assert {f"{t}_{n}" for t in quick_dagger.TRACKS
            for n in range(1, len(quick_dagger.ROUNDS) + 1)} <= collected
    assert set(split.TRAIN) <= collected
    assert all(s.get("skip_if") for s in stages[:names.index("t0")] if s["run"] == "train")
    # its rounds learn from every round so far, quick_dagger's among them
    for n, (name, _) in enumerate(ten_dagger.ROUNDS, 1):
        args = stages[names.index(name)]["args"]
        own = [ten_dagger.store(t, k) for k in range(1, n + 1) for t in split.TRAIN]
        assert f"--config.data.upweight_stores={','.join(prior + own)}" in args
    # k3, t3's kart-frame variant: t3's data and flags, from t3, with model.state_frame=kart
    variant, t3 = (stages[names.index(n)]["args"] for n in (ten_dagger.KART[0], "t3"))
    changed = {"--config.model.state_frame=kart", f"--config.train.steps={ten_dagger.KART[1]}",
               f"--config.init_from={ten_dagger.PLAN.model(3)}"}
    assert changed <= set(variant) and (set(variant) - changed) - {
        a for a in variant if a.startswith("runs/")} <= set(t3)
    assert len(variant) == len(t3) + 1 and names.index("t3") < names.index(ten_dagger.KART[0])
    assert not _round_seeds(ten_dagger) & (_round_seeds(quick_dagger) | _round_seeds(five_dagger))
    assert len({ten_dagger.PLAN.data, quick_dagger.PLAN.data, five_dagger.PLAN.data}) == 3


def test_the_report_says_how_its_evaluations_were_played(tmp_path):
    # a screen (10 runs on seeds 9000+) is not called the protocol
    for track in ("lighthouse", "zengarden"):
        (tmp_path / "screen" / track).mkdir(parents=True)
        (tmp_path / "screen" / track / "summary.json").write_text(json.dumps(
            _summary(track, {"coach": 608, "ai": 660}, runs=10, base_seed=9000)))
    assert track_report.main(["--evals", str(tmp_path / "screen"), "--out",
                              str(tmp_path / "out")]) == 0
    text = (tmp_path / "out" / "results.md").read_text()
    assert "(10 runs a controller, race seeds 9000+;" in text and "20 runs a controller" not in text


def test_the_track_experiment_keeps_held_out_tracks_out_of_training():
    from configs.tracks import split

    assert len(split.TRAIN) <= 10 and len(split.HELD_OUT) >= 8
    assert set(split.TRAIN) <= set(split.RACE_TRACKS) and not set(split.TRAIN) & set(
        split.HELD_OUT)
    stages = experiment.load_stages("configs/tracks/baselines.py")
    evaluated = [s["args"][s["args"].index("--track") + 1] for s in stages
                 if s["run"] == "evaluate"]
    assert sorted(evaluated) == sorted(split.RACE_TRACKS)
    report = experiment.command(stages[-1], python="python")
    assert report[:3] == ["python", "-m", "jaxkart.track_report"]


def test_only_training_tracks_are_collected_and_every_model_trains_on_them_alone():
    from configs.tracks import collect, split

    assert collect.get_config("zengarden").track == "zengarden"
    seeds = {collect.get_config(t).base_seed for t in split.TRAIN}
    assert len(seeds) == len(split.TRAIN) and min(seeds) >= 70_000  # no evaluation's seeds
    with pytest.raises(ValueError, match="not a training track"):
        collect.get_config(split.HELD_OUT[0])
    stages = experiment.load_stages("configs/tracks/multitrack.py")
    stores = {arg.split("=", 1)[1] for s in stages if s["run"] == "train"
              for arg in s["args"] if arg.startswith("--config.data.store=")}
    assert stores == {",".join(collect.store(t) for t in split.TRAIN)}
    assert {s["config"].split(":")[1] for s in stages if s["run"] == "collect"} == set(split.TRAIN)


def test_more_laps_of_a_track_take_new_seeds_and_their_own_store():
    from configs.tracks import collect, split

    base, more = collect.get_config("zengarden"), collect.get_config("zengarden_x5")
    count = lambda c: sum(g["episodes"] for g in c.schedule)  # noqa: E731
    assert (count(base), count(more)) == (30, 150) and more.track == "zengarden"
    assert more.store == collect.store("zengarden") + "_x5" != base.store
    first = set(range(base.base_seed, base.base_seed + 30))
    assert not first & set(range(more.base_seed, more.base_seed + 150))
    assert more.base_seed + 150 <= collect.get_config(split.TRAIN[2]).base_seed  # no overlap
    assert [g["noise_level"] for g in more.schedule] == [g["noise_level"] for g in base.schedule]
    for bad in ("mines_x5", "zengarden_x7"):
        with pytest.raises(ValueError, match="not a training track"):
            collect.get_config(bad)
    # The volume experiment trains on those laps only, and screens on seeds no evaluation uses.
    stages = experiment.load_stages("configs/tracks/volume.py")
    assert {a for s in stages if s["run"] == "train" for a in s["args"]
            if a.startswith("--config.data.store=")} == {f"--config.data.store={more.store}"}
    screens = [s["args"] for s in stages if s["run"] == "evaluate"]
    assert screens[:-1] and all(a[a.index("--base_seed") + 1] == "9000" for a in screens[:-1])
    assert "--base_seed" not in screens[-1]  # the protocol (seeds 1234+) after the screens


@pytest.mark.parametrize("name", ["end_to_end", "five_tracks"])
def test_the_end_to_end_dt_trains_on_its_tracks_only_and_meets_every_held_out_one(name):
    import importlib

    from configs.tracks import collect, end_to_end, split

    config = importlib.import_module(f"configs.tracks.{name}")
    tag = "5" if name == "five_tracks" else ""
    stages = experiment.load_stages(f"configs/tracks/{name}.py")
    trains = [s for s in stages if s["run"] == "train"]
    [dt, *more] = [s for s in trains if s["workdir"].startswith(config.R)]
    [store] = [a for a in dt["args"] if a.startswith("--config.data.store=")]
    assert store.split("=", 1)[1].split(",") == [collect.store(f"{t}_x5") for t in config.TRACKS]
    # each training stage on the same stores, from the one before; the first from a model that
    # an earlier stage of the same file trains (so the command runs from nothing)
    assert [s["name"] for s in [dt, *more]] == [n for n, _ in config.STAGES]
    for before, stage in zip([dt, *more][:-1], more, strict=True):
        assert store in stage["args"]
        assert f"--config.init_from={before['workdir']}" in stage["args"]
    earlier = [s["workdir"] for s in trains[:trains.index(dt)]]
    assert any(f"--config.init_from={w}" in dt["args"] for w in earlier)
    assert set(config.TRACKS) <= set(split.TRAIN)
    collected = {s["config"].split(":")[1] for s in stages if s["run"] == "collect"}
    assert {f"{t}_x5" for t in config.TRACKS} <= collected
    assert collected <= {f"{t}_x5" for t in split.TRAIN}
    # Every held-out track is evaluated with the protocol (seeds 1234+), never screened or
    # collected; the training tracks are screened on seeds 9000+ before their protocol.
    assert sorted(end_to_end.HELD_OUT) == sorted(split.HELD_OUT)
    evals = {s["name"]: s["args"] for s in stages if s["run"] == "evaluate"}
    for track in split.HELD_OUT:
        args = evals[f"heldout{tag}_{track}"]
        assert args[args.index("--track") + 1] == track and "--base_seed" not in args
        assert args[args.index("--runs") + 1] == "20"
    screened = {a[a.index("--track") + 1] for n, a in evals.items() if n.startswith("screen")}
    assert screened == set(config.TRACKS)
    assert all(evals[f"screen{tag}_{t}"][evals[f"screen{tag}_{t}"].index("--base_seed") + 1]
               == "9000" for t in config.TRACKS)
    names = [s["name"] for s in stages]
    last = names.index(config.STAGES[-1][0])
    assert last < min(names.index(n) for n in evals) and names[-1] == f"report{tag}"
    # the protocol plays the last stage's model, and the report names the training tracks
    assert all(f"dt:{config.R}/{config.STAGES[-1][0]}#" in evals[f"eval{tag}_{t}"][1]
               for t in config.TRACKS)
    report = stages[-1]["args"]
    assert report[report.index("--train") + 1] == ",".join(config.TRACKS)
    assert report[report.index("--evals") + 1] == f"{config.R}/eval"


def test_the_models_join_every_tracks_evaluation_rgb_first():
    from configs.tracks import baselines, evaluate_models, multitrack, split

    stages = experiment.load_stages("configs/tracks/evaluate_models.py")
    evals = [s for s in stages if s["run"] == "evaluate"]
    controllers = {s["name"]: s["args"][s["args"].index("--controllers") + 1].split(",")
                   for s in evals}
    for track in split.RACE_TRACKS:
        rgb, both = controllers[f"eval_rgb_{track}"], controllers[f"eval_{track}"]
        assert rgb == baselines.CONTROLLERS.split(",") + evaluate_models.MODELS[:1]
        assert both == baselines.CONTROLLERS.split(",") + evaluate_models.MODELS
    names = [s["name"] for s in stages]
    assert max(names.index(f"eval_rgb_{t}") for t in split.RACE_TRACKS) < min(
        names.index(f"eval_{t}") for t in split.RACE_TRACKS) and names[-1] == "report"
    # Every model asks each track for a return from its length alone.
    assert all("#target_per_metre=" in m for m in evaluate_models.MODELS)
    # The DTs' timestep table covers the longest time limit of any track (the committed table's).
    limits = [r["time_limit"] for r in
              json.loads((ROOT / "results/tracks/results.json").read_text())["rows"]]
    from configs.tracks import dagger

    dts = [s for f in ("configs/tracks/multitrack.py", "configs/tracks/dagger.py")
           for s in experiment.load_stages(f) if s["config"] == "configs/drift.py"]
    assert len(dts) == 5 + dagger.ROUNDS and max(limits) > 2000
    for s in dts:
        assert f"--config.model.max_timestep={multitrack.MAX_TIMESTEP}" in s["args"]
    assert multitrack.MAX_TIMESTEP >= max(limits)


def test_dagger_rounds_chain_learners_and_seeds_on_the_training_tracks_only():
    from configs.tracks import dagger, split

    one, two = dagger.get_config("zengarden_1"), dagger.get_config("zengarden_2")
    [g1], [g2] = one.schedule, two.schedule
    assert (g1["beta"], g2["beta"]) == (0.5, 0.25)
    assert g1["learner"] == f"dt:{dagger.workdir(0)}" and g2["learner"] == f"dt:{dagger.workdir(1)}"
    assert g1["target_per_metre"] == list(dagger.TARGETS_PER_METRE)
    seeds = {dagger.get_config(f"{t}_{n}").base_seed + i for t in split.TRAIN
             for n in range(1, dagger.ROUNDS + 1) for i in range(dagger.EPISODES)}
    assert len(seeds) == len(split.TRAIN) * dagger.ROUNDS * dagger.EPISODES
    assert min(seeds) >= 80_000  # never an evaluation's (1234 + r) or a screen's (9000 + r)
    for bad in ("black_forest_1", "zengarden_0", "zengarden"):
        with pytest.raises(ValueError, match="training track"):
            dagger.get_config(bad)
    # round 2 trains on the coach laps and both rounds' laps, from round 1's model
    stage = dagger.train_round(2)
    stores = next(a for a in stage["args"] if a.startswith("--config.data.store=")).split("=")[1]
    assert len(stores.split(",")) == 3 * len(split.TRAIN)
    assert f"--config.init_from={dagger.workdir(1)}" in stage["args"]


@pytest.mark.parametrize("plan, start", [("five_dagger", "runs/tracks/five_tracks/dt5"),
                                         ("quick_dagger", "results/tracks/quick_dagger/models/b0"),
                                         ("ten_dagger", "results/tracks/ten_dagger/models/t0")])
def test_dagger_rounds_start_from_their_learner_and_label_every_state_with_the_coach(plan, start):
    import importlib

    from configs.tracks import evaluate_models, multitrack, split

    config = importlib.import_module(f"configs.tracks.{plan}")
    stages = experiment.load_stages(f"configs/tracks/{plan}.py")
    by_name = {s["name"]: s for s in stages}
    # Round 1's learner is the plan's start (five_tracks.py's last model, quick_dagger's base);
    # each round mixes with the coach at 0.5 ** N in its first group and drives alone in its
    # second, asked for the protocol's target.
    first = config.get_config("candela_city_1")
    mixed, alone = first.schedule
    assert mixed["learner"] == alone["learner"] == f"dt:{start}"
    assert (mixed["beta"], alone["beta"]) == (0.5, 0.0)
    assert mixed["target_per_metre"] == [evaluate_models.TARGET_PER_METRE]
    assert mixed["perturb_max_steps"] == 15 and first.store == config.store("candela_city", 1)
    # Race seeds of every round and track are distinct and none an evaluation's or a screen's.
    seeds = [config.get_config(f"{t}_{n}").base_seed + i for t in config.TRACKS
             for n in range(1, len(config.ROUNDS) + 1)
             for i in range(sum(k for _, k in config.PLAN.groups))]
    assert len(set(seeds)) == len(seeds) and min(seeds) > 100_000
    other = next(t for t in (*split.TRAIN, *split.HELD_OUT) if t not in config.TRACKS)
    for bad in (f"{other}_1", "candela_city_0", f"candela_city_{len(config.ROUNDS) + 1}"):
        with pytest.raises(ValueError, match="training track"):
            config.get_config(bad)
    # Round N trains from round N-1 on the coach laps and rounds 1..N, those upweighted.
    for n, (name, _) in enumerate(config.ROUNDS, 1):
        args = by_name[name]["args"]
        stores = next(a for a in args if a.startswith("--config.data.store=")).split("=")[1]
        rounds = [*config.PLAN.prior_rounds,
                  *(config.store(t, r) for r in range(1, n + 1) for t in config.TRACKS)]
        assert stores.split(",") == [*config.PLAN.coach_stores, *rounds]
        assert f"--config.init_from={config.PLAN.model(n - 1)}" in args
        assert f"--config.data.upweight_stores={','.join(rounds)}" in args
        assert "--config.model.frozen_encoder=False" in args
        names = [s["name"] for s in stages]
        collected = max(names.index(f"collect_{t}_{name}") for t in config.TRACKS)
        assert collected < names.index(name)
        if n > config.PLAN.gray_rounds:
            assert f"{name}_gray" not in by_name
            continue
        assert names.index(name) < names.index(f"{name}_gray")
        # the gray twin: the same data and steps, from the twin before (round 0: dt5's RGB)
        gray = by_name[f"{name}_gray"]["args"]
        assert multitrack.GRAY in gray and multitrack.GRAY not in args
        assert [a for a in gray if "grayscale" not in a and "init_from" not in a] == [
            a for a in args if "init_from" not in a]
        assert f"--config.init_from={config.PLAN.model(n - 1, gray=n > 1)}" in gray
    # Screens on seeds 9000+ of the training tracks only; the held-out tracks see the protocol.
    evals = {n: s["args"] for n, s in by_name.items() if s["run"] == "evaluate"}
    assert {a[a.index("--track") + 1] for n, a in evals.items() if n.startswith("screen")} == set(
        config.TRACKS) and set(config.TRACKS) <= set(split.TRAIN)
    assert all(a[a.index("--base_seed") + 1] == "9000" for n, a in evals.items()
               if n.startswith("screen"))
    assert {n.split("_", 1)[1] for n in evals if n.startswith("heldout_")} == set(split.HELD_OUT)
    assert all("--base_seed" not in a for n, a in evals.items() if not n.startswith("screen"))
    # the protocol plays the picked rounds' RGB models, each under its own row, after every screen
    # (a pick is a round, or a model path: a variant's export, made by an earlier stage)
    names = [s["name"] for s in stages]
    picks = config.PROTOCOL_ROUNDS
    assert picks and all(1 <= n <= len(config.ROUNDS) for n, _ in picks if isinstance(n, int))
    exports = {s["args"][1]: i for i, s in enumerate(stages) if s["name"].startswith("export_")}
    assert all(exports[n] < names.index("eval_lighthouse") for n, _ in picks if isinstance(n, str))
    for n, a in evals.items():
        if not n.startswith("screen"):
            controllers = a[a.index("--controllers") + 1].split(",")
            models = [c for c in controllers if "=dt:" in c]
            assert [m.split("=dt:")[1].split("#")[0] for m in models] == [
                config.PLAN.model(k) if isinstance(k, int) else k for k, _ in picks]
            assert [m.split("=")[0] for m in models] == [row for _, row in picks]
            assert len(set(controllers)) == len(controllers) and "_gray" not in a[1]
    assert max(i for i, n in enumerate(names) if n.startswith("screen")) < names.index(
        "eval_lighthouse") and stages[-1]["name"] == "report"
