"""Experiments as config files: the lighthouse stages load, validate and chain correctly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from configs.lighthouse import stages as stages_module
from jaxkart import collect, experiment, training

ROOT = Path(__file__).parent.parent
EXPERIMENTS = ["configs/lighthouse/closed_loop.py", "configs/lighthouse/planner_dagger.py",
               "configs/lighthouse/dt_online.py", "configs/lighthouse/dt_explore.py",
               "configs/lighthouse/nodrift_explore.py", "configs/lighthouse/drift_hold.py",
               "configs/lighthouse/drift_macro.py", "configs/lighthouse/final.py",
               "configs/lighthouse/paper.py", "configs/lighthouse/nodrift_top.py"]


def load_config(spec: str):
    """A stage's config file[:arg], as ml_collections' config flag loads it."""
    path, _, arg = spec.partition(":")
    namespace = {}
    code = compile(Path(ROOT / path).read_text(), path, "exec")
    exec(code, namespace)  # noqa: S102 (the project's own config files)
    return namespace["get_config"](arg) if arg else namespace["get_config"]()


@pytest.mark.parametrize("path", EXPERIMENTS)
def test_every_stage_config_loads_and_validates(path):
    stages = experiment.load_stages(ROOT / path)
    for stage in stages:
        if stage["run"] == "train":
            training.validate_config(load_config(stage["config"]))
        elif stage["run"] == "collect":
            collect.expand_schedule(load_config(stage["config"]))


def test_rounds_chain_and_never_use_evaluation_seeds():
    stages = {s["name"]: s for s in experiment.load_stages(ROOT / EXPERIMENTS[0])}
    eval_seeds = set(range(1234, 1234 + 20))
    seen_seeds = set()
    for name, stage in stages.items():
        if stage["run"] != "collect":
            continue
        specs = collect.expand_schedule(load_config(stage["config"]))
        seeds = {s.seed for s in specs}
        assert not seeds & eval_seeds, name
        assert not seeds & seen_seeds, f"{name} reuses another store's seeds"
        seen_seeds |= seeds
    # Round n's rollouts are driven by round n-1's model, and round n trains from it.
    for n in (1, 2, 3, 4, 5):
        rollout = collect.expand_schedule(load_config(stages[f"collect_planner_r{n}"]["config"]))
        previous = stages["planner_r0" if n == 1 else f"planner_r{n - 1}"]["workdir"]
        assert rollout[0].learner == f"planner:{previous}"
        assert rollout[0].beta == pytest.approx(0.5 ** n)
        config = load_config(stages[f"planner_r{n}"]["config"])
        assert config.init_from == previous
        stores = config.data.store.split(",")
        assert stores[0] == "data/lighthouse_paper" and len(stores) == n + 1
    for n in (1, 2):
        rollout = collect.expand_schedule(load_config(stages[f"collect_dt_r{n}"]["config"]))
        assert rollout[0].beta == 0.0 and len({s.target_return for s in rollout}) > 1
        executed = load_config(stages[f"drift_r{n}"]["config"])
        expert = load_config(stages[f"drift_r{n}_expert"]["config"])
        assert executed.data.action_labels == "executed"
        assert expert.data.action_labels == "expert"
        assert executed.data.store == expert.data.store  # the same episodes, other labels
    # The no-drift lane: its own model of the last round drives, the no-drift coach labels, the
    # no-drift data and the lane's rounds so far train the next one from the last.
    # Its behaviour-cloning control: the same, on its own rollouts, without return inputs.
    for model, lane, returns in (("nodrift_x", "ndx", True), ("nodrift_bc_x", "ndb", False)):
        for n in range(1, stages_module.NODRIFT_ROUNDS + 1):
            rollout = collect.expand_schedule(
                load_config(stages[f"collect_{lane}_r{n}"]["config"]))
            previous = stages[f"{model}{n - 1}"]["workdir"]
            assert {s.learner for s in rollout} == {f"dt:{previous}"}
            assert all(s.drift is False and s.steer_noise > 0 and s.beta == 0.0 for s in rollout)
            config = load_config(stages[f"{model}{n}"]["config"])
            assert config.init_from == previous and config.data.action_labels == "expert"
            assert config.data.store.split(",") == (
                ["data/lighthouse_nodrift"]
                + [f"data/closed_loop/{lane}_r{r}" for r in range(1, n + 1)])
            assert config.model.predict == ("steer",) and config.data.episode_filter == "nodrift"
            assert config.model.condition_on_return is returns
        first = load_config(stages[f"{model}0"]["config"])
        assert first.init_encoder_from == "results/lighthouse/model"
        assert first.model.frozen_encoder and first.model.condition_on_return is returns
    # The drift-macro lane, per training seed: each seed's own models and rollouts, driven
    # with the macro, every round training from the one before on both hold sets and its own.
    from configs.lighthouse import dt

    workdirs = set()
    for family, seed in [(f, s) for f in ("drift", "full") for s in stages_module.MACRO_SEEDS]:
        suffix, lane = (f"_s{seed}" if seed else ""), dt.MACRO_LANES[family]
        first = load_config(stages[f"{family}_macro{suffix}"]["config"])
        assert ("acceleration" in first.model.predict) is (family == "full")
        assert first.init_from == "results/lighthouse/model" and first.seed == seed
        assert first.data.shuffle_seed == seed
        assert first.data.store == "data/lighthouse_hold,data/lighthouse_hold_focus"
        for n in range(1, stages_module.MACRO_ROUNDS + 1):
            rollout = collect.expand_schedule(
                load_config(stages[f"collect_{lane}_r{n}{suffix}"]["config"]))
            previous = stages[f"{family}_macro{n - 1 if n > 1 else ''}{suffix}"]["workdir"]
            assert {s.learner for s in rollout} == {f"dt:{previous}"}
            assert {(s.hold_steps, s.cooldown_steps) for s in rollout} == {dt.MACRO}
            config = load_config(stages[f"{family}_macro{n}{suffix}"]["config"])
            assert config.init_from == previous and config.seed == seed
            assert config.model.predict == first.model.predict
            assert config.data.action_labels == "executed"  # the Online DT's way
            assert config.data.store.split(",")[2:] == [
                f"data/closed_loop/{lane}_r{r}{suffix}" for r in range(1, n + 1)]
            workdirs.add(stages[f"{family}_macro{n}{suffix}"]["workdir"])
    assert len(workdirs) == 2 * len(stages_module.MACRO_SEEDS) * stages_module.MACRO_ROUNDS
    fixed = load_config(stages["drift_macro_fixed"]["config"])
    assert fixed.init_from == stages["drift_macro"]["workdir"]
    assert fixed.data.store == "data/lighthouse_hold_macro"
    macro_data = collect.expand_schedule(load_config(stages["collect_hold_macro"]["config"]))
    assert {(s.drift_hold, s.drift_hold_min, s.drift_cooldown) for s in macro_data} == {
        (dt.MACRO[0], dt.MACRO[0], dt.MACRO[1])}
    for bad in ("drift_macro_expert", "drift_macroX", "full_macro2x_s1"):
        with pytest.raises(ValueError, match="unknown DT stage"):
            load_config(f"configs/lighthouse/dt.py:{bad}")
    control = load_config(stages["drift_macro1_expert"]["config"])
    assert control.data.action_labels == "expert"  # DAgger's labels on the same rollouts
    assert control.data.store == load_config(stages["drift_macro1"]["config"]).data.store
    assert control.init_from == stages["drift_macro"]["workdir"]
    rows = stages_module.macro_rows(1, seed=2)
    assert rows[2].startswith("DriftModel_r1_macro_s2=dt:runs/closed_loop/drift_macro_r1_s2#")
    assert f"#hold={dt.MACRO[0]}#cooldown={dt.MACRO[1]}" in rows[2]
    assert rows[3].startswith("DriftModel_r1_macro_l2_s2=") and rows[3].endswith(
        f"#drift_threshold={stages_module.MACRO_THRESHOLD:g}")


def test_the_end_to_end_macro_dt_starts_from_the_multi_track_dt_on_the_macro_coachs_laps():
    from configs.lighthouse import dt, e2e_macro, paths
    from configs.tracks import end_to_end

    stages = {s["name"]: s for s in experiment.load_stages("configs/lighthouse/e2e_macro.py")}
    names = list(stages)
    train = stages["drift_e2e_macro"]
    args = train["args"]
    assert f"--config.data.store={paths.HOLD_MACRO},{paths.HOLD_START}" in args
    assert "--config.model.frozen_encoder=False" in args  # the encoder trains
    # from the multi-track DT's last stage, which the same file trains first (from nothing)
    init = f"{end_to_end.R}/{end_to_end.STAGES[-1][0]}"
    assert f"--config.init_from={init}" in args
    assert names.index(end_to_end.STAGES[-1][0]) < names.index("drift_e2e_macro")
    assert stages[end_to_end.STAGES[-1][0]]["workdir"] == init
    for store in ("collect_hold_macro", "collect_hold_macro_start"):
        assert names.index(store) < names.index("drift_e2e_macro")
    # screened on seeds no evaluation uses, with the macro, before any protocol row
    screen = stages["screen_e2e_macro"]["args"]
    assert screen[screen.index("--base_seed") + 1] == "9000"
    rows = screen[screen.index("--controllers") + 1].split(",")
    hold, cooldown = dt.MACRO
    assert [r for r in rows if r.startswith("DriftModel")] == [
        f"DriftModel_e2e_macro_t{t}=dt:{e2e_macro.R}#target={t}#hold={hold}#cooldown={cooldown}"
        for t in e2e_macro.TARGETS]
    # the protocol only after the screen, at the target it picked; each training seed alike
    assert names.index("screen_e2e_macro") < min(
        names.index(n) for n, s in stages.items() if s["run"] == "evaluate" and n != "screen_e2e_macro")
    for seed in e2e_macro.SEEDS:
        suffix = f"_s{seed}" if seed else ""
        args = stages[f"drift_e2e_macro{suffix}"]["args"]
        assert f"--config.seed={seed}" in args and f"--config.data.shuffle_seed={seed}" in args
        assert stages[f"drift_e2e_macro{suffix}"]["workdir"] == e2e_macro.workdir(seed)
        assert [a for a in args if "seed" not in a] == [a for a in train["args"] if "seed" not in a]
        rows = stages[f"eval_e2e_macro{suffix}"]["args"][1].split(",")
        assert rows[-1] == (f"DriftModel_e2e_macro_s{seed}=dt:{e2e_macro.workdir(seed)}"
                            f"#target={e2e_macro.PICKED}#hold={hold}#cooldown={cooldown}")
    assert len({e2e_macro.workdir(seed) for seed in e2e_macro.SEEDS}) == len(e2e_macro.SEEDS)


def test_the_shipped_start_runs_the_same_recipe_from_the_committed_dt_alone():
    from configs.lighthouse import e2e_macro_shipped
    from configs.tracks import multitrack

    stages = experiment.load_stages("configs/lighthouse/e2e_macro_shipped.py")
    by_name = {s["name"]: s for s in stages}
    names = [s["name"] for s in stages]
    # from nothing: the two stores, then the trainings, with no multi-track stage before them
    assert names[:2] == ["collect_hold_macro", "collect_hold_macro_start"]
    assert not any(s["run"] == "train" and s["workdir"].startswith("runs/tracks") for s in stages)
    assert os.path.isfile(os.path.join(multitrack.SHIPPED, "model.json"))  # committed
    macro = {s["name"]: s for s in experiment.load_stages("configs/lighthouse/e2e_macro.py")}
    predict = "--config.model.predict=('steer', 'acceleration', 'drift')"
    no_returns = "--config.model.condition_on_return=False"
    for family, row in (("drift", "DriftModel"), ("full", "FullModel"), ("bc", "BC")):
        for seed in e2e_macro_shipped.SEEDS:
            suffix = f"_s{seed}" if seed else ""
            train = by_name[f"{family}_e2e_shipped{suffix}"]
            assert train["workdir"] == f"runs/closed_loop/{family}_e2e_shipped{suffix}"
            assert f"--config.init_from={multitrack.SHIPPED}" in train["args"]
            # everything else as e2e_macro.py's DriftModel of the same seed, but what the
            # family learns and sees
            same = macro[f"drift_e2e_macro{suffix}"]["args"]
            assert [a for a in train["args"] if "init_from" not in a
                    and a not in (predict, no_returns)] == [a for a in same if "init_from" not in a]
            assert (predict in train["args"]) == (family != "drift")
            assert (no_returns in train["args"]) == (family == "bc")
            evaluation = by_name[f"eval_{family}_e2e_shipped_s{seed}"]["args"]
            assert evaluation[evaluation.index("--out") + 1] == "runs/closed_loop/eval"
            rows = evaluation[1].split(",")
            assert rows[-1].startswith(f"{row}_e2e_shipped_s{seed}=dt:{train['workdir']}#")
            assert names.index(train["name"]) < names.index(f"eval_{family}_e2e_shipped_s{seed}")
            if family != "bc":  # a screen picks the target before any protocol row
                assert (names.index(f"screen_{family}_e2e_shipped")
                        < names.index(f"eval_{family}_e2e_shipped_s{seed}"))
    # the DriftModel's three seeds come first
    assert names.index("eval_drift_e2e_shipped_s2") < names.index("full_e2e_shipped")


def test_the_end_to_end_rounds_continue_from_the_round_before_on_its_own_laps():
    from configs.lighthouse import dagger_collect, e2e_rounds

    stages = experiment.load_stages("configs/lighthouse/e2e_rounds.py")
    by_name = {s["name"]: s for s in stages}
    names = [s["name"] for s in stages]
    # from nothing: round 0 is e2e_macro_shipped's own stage (the same workdir and arguments)
    shipped = {s["name"]: s for s in experiment.load_stages("configs/lighthouse/e2e_macro_shipped.py")}
    assert names[:3] == ["collect_hold_macro", "collect_hold_macro_start", "drift_e2e_shipped"]
    assert by_name["drift_e2e_shipped"] == shipped["drift_e2e_shipped"]
    seeds = set()
    for n in range(1, e2e_rounds.ROUNDS + 1):
        ode, dagger = by_name[f"drift_e2e_r{n}"], by_name[f"drift_e2e_r{n}_expert"]
        for train in (ode, dagger):
            assert f"--config.init_from={e2e_rounds.learner(n - 1)}" in train["args"]
            stores = next(a for a in train["args"] if a.startswith("--config.data.store="))
            assert f"data/closed_loop/e2m_r{n}" in stores.split(",")
            for lane in ("e2m", "e2x"):  # the rollouts come before the trainings on them
                assert names.index(f"collect_{lane}_r{n}") < names.index(train["name"])
        # the last --config.data.action_labels wins (absl): executed for the Online DT's,
        # the recipe's coach steer for DAgger's, which alone sees the noisy laps
        labels = [[a for a in t["args"] if "action_labels" in a][-1] for t in (ode, dagger)]
        assert labels == ["--config.data.action_labels=executed",
                          "--config.data.action_labels=expert_steer"]
        assert "e2x" not in next(a for a in ode["args"] if "data.store" in a)
        assert f"data/closed_loop/e2x_r{n}" in next(a for a in dagger["args"] if "data.store" in a)
        # DAgger's labels for the drift decision too: the same data as the steer's, from the
        # same round before, into its own workdir
        both = by_name[f"drift_e2e_r{n}_expert_drift"]
        assert [a for a in both["args"] if "action_labels" in a][-1] == (
            "--config.data.action_labels=expert_steer_drift")
        assert ([a for a in both["args"] if "data.store" in a or "init_from" in a]
                == [a for a in dagger["args"] if "data.store" in a or "init_from" in a])
        assert len({ode["workdir"], dagger["workdir"], both["workdir"]}) == 3
        # the screen (race seeds 9000+) before the protocol's rows
        assert names.index(f"screen_e2e_r{n}") < names.index(f"eval_e2e_r{n}")
        screen = by_name[f"screen_e2e_r{n}"]["args"]
        assert screen[screen.index("--base_seed") + 1] == "9000"
        rows = by_name[f"eval_e2e_r{n}"]["args"][1].split(",")
        assert f"DriftModel_e2e_r{n}_s0=dt:{ode['workdir']}#target=340#hold=16#cooldown=6" in rows
        for lane in ("e2m", "e2x"):
            config = dagger_collect.get_config(f"{lane}{n}")
            [group] = config.schedule
            assert group["learner"] == f"dt:{e2e_rounds.learner(n - 1)}"
            assert (group.get("steer_noise", 0) > 0) == (lane == "e2x")
            assert group["beta"] == 0.0 and group["perturb_max_steps"] == 15
            seeds.add(config.base_seed)
        # the other training seeds: their own rollouts and round 0, the lane's variant alone
        for seed in e2e_rounds.SEEDS[1:]:
            assert f"drift_e2e_r{n}_s{seed}" not in by_name
            train = by_name[f"drift_e2e_r{n}_expert_s{seed}"]
            assert train["workdir"] == f"runs/closed_loop/drift_e2e_r{n}_expert_s{seed}"
            assert f"--config.init_from={e2e_rounds.learner(n - 1, seed)}" in train["args"]
            assert f"--config.seed={seed}" in train["args"]
            stores = next(a for a in train["args"] if "data.store" in a).split("=", 1)[1]
            assert {f"data/closed_loop/e2m_r{n}_s{seed}", f"data/closed_loop/e2x_r{n}_s{seed}"} < set(
                stores.split(","))
            for lane in ("e2m", "e2x"):
                config = dagger_collect.get_config(f"{lane}{n}_s{seed}")
                assert config.schedule[0]["learner"] == f"dt:{e2e_rounds.learner(n - 1, seed)}"
                seeds.add(config.base_seed)
    if e2e_rounds.ROUNDS == 1:
        assert e2e_rounds.learner(0, 2) == "runs/closed_loop/drift_e2e_shipped_s2"
    # the FullModel and the behaviour-cloning control through the same round, seed by seed:
    # each its own round 0 (e2e_macro_shipped's stages) and rollouts, acceleration learned
    predict = "--config.model.predict=('steer', 'acceleration', 'drift')"
    for family, (lanes, model) in [(f, e2e_rounds.FAMILIES[f]) for f in e2e_rounds.OTHER_SEEDS]:
        for seed in e2e_rounds.OTHER_SEEDS[family]:
            tail = f"_s{seed}" if seed else ""
            base = f"{family}_e2e_shipped{tail}"
            assert by_name[base] == shipped[base]
            assert e2e_rounds.learner(0, seed, family) == f"runs/closed_loop/{base}"
            for n in range(1, e2e_rounds.ROUNDS + 1):
                train = by_name[f"{family}_e2e_r{n}_expert{tail}"]
                assert predict in train["args"] and f"--config.seed={seed}" in train["args"]
                assert (("--config.model.condition_on_return=False" in train["args"])
                        == (family == "bc"))
                assert (f"--config.init_from={e2e_rounds.learner(n - 1, seed, family)}"
                        in train["args"])
                stores = next(a for a in train["args"] if "data.store" in a).split("=", 1)[1]
                stores = stores.split(",")
                assert {f"data/closed_loop/{lane}_r{n}{tail}" for lane in lanes} <= set(stores)
                assert not any(other in store for store in stores for f, (ls, _) in
                               e2e_rounds.FAMILIES.items() if f != family for other in ls)
                assert names.index(base) < names.index(train["name"])
                for lane in lanes:
                    assert names.index(f"collect_{lane}_r{n}{tail}") < names.index(train["name"])
                    config = dagger_collect.get_config(f"{lane}{n}{tail}")
                    assert (config.schedule[0]["learner"]
                            == f"dt:{e2e_rounds.learner(n - 1, seed, family)}")
                    seeds.add(config.base_seed)
                evaluation = f"eval_{family}_e2e_r{n}{tail}"
                if seed == 0 and family == "full":
                    assert names.index(f"screen_full_e2e_r{n}") < names.index(evaluation)
                rows = by_name[evaluation]["args"][1].split(",")
                assert rows[-1].startswith(f"{model}_e2e_r{n}_expert_s{seed}=dt:"
                                           f"{train['workdir']}#")
    def own_round(n, train, before, lanes, screen_name):
        """A variant's own round n: its round before drove the rollouts (collected first, on
        race seeds of their own), and the screen plays both."""
        for lane in lanes:
            assert names.index(f"collect_{lane}_r{n}") < names.index(train["name"])
            config = dagger_collect.get_config(f"{lane}{n}")
            assert config.schedule[0]["learner"] == f"dt:{before}"
            seeds.add(config.base_seed)
        screen = by_name[screen_name]["args"][1]
        assert f"dt:{before}#" in screen and f"dt:{train['workdir']}#" in screen

    # the drift-label variant's own rounds: its round before drives, its data adds up
    for n in range(2, e2e_rounds.DRIFT_LABEL_ROUNDS + 1):
        train = by_name[f"drift_e2e_r{n}_expert_drift"]
        before = e2e_rounds.workdir(n - 1, 0, "expert_drift")
        assert f"--config.init_from={before}" in train["args"]
        stores = next(a for a in train["args"] if "data.store" in a).split("=", 1)[1].split(",")
        assert {"data/closed_loop/e2m_r1", "data/closed_loop/e2x_r1",
                f"data/closed_loop/d2m_r{n}", f"data/closed_loop/d2x_r{n}"} <= set(stores)
        own_round(n, train, before, ("d2m", "d2x"), f"screen_e2e_r{n}_drift")
    # the fast laps alone: round 1's model on round 1's data, its best quarter by return
    top, round1 = by_name["drift_e2e_r1_top"], by_name["drift_e2e_r1_expert"]
    assert f"--config.init_from={e2e_rounds.learner(1)}" in top["args"]
    assert f"--config.data.top_fraction={e2e_rounds.TOP_FRACTION}" in top["args"]
    assert ([a for a in top["args"] if "data.store" in a]
            == [a for a in round1["args"] if "data.store" in a])
    assert names.index("drift_e2e_r1_top") < names.index("screen_e2e_r1_top")
    assert f"dt:{top['workdir']}#" in by_name["screen_e2e_r1_top"]["args"][1]
    for seed in e2e_rounds.SEEDS[1:]:  # each seed's own round 1, its protocol row after it
        top = by_name[f"drift_e2e_r1_top_s{seed}"]
        assert f"--config.init_from={e2e_rounds.learner(1, seed)}" in top["args"]
        assert names.index(top["name"]) < names.index(f"eval_e2e_r1_top_s{seed}")
    for n in range(2, e2e_rounds.TOP_ROUNDS + 1):  # the fast-laps model drives its next round
        top = by_name[f"drift_e2e_r{n}_top"]
        assert f"--config.init_from={e2e_rounds.top_workdir(0, n - 1)}" in top["args"]
        stores = next(a for a in top["args"] if "data.store" in a).split("=", 1)[1].split(",")
        assert {"data/closed_loop/e2m_r1", f"data/closed_loop/t2m_r{n}",
                f"data/closed_loop/t2x_r{n}"} <= set(stores)
        own_round(n, top, e2e_rounds.top_workdir(0, n - 1), ("t2m", "t2x"), f"screen_e2e_r{n}_top")
    runs = len(e2e_rounds.SEEDS) + sum(map(len, e2e_rounds.OTHER_SEEDS.values()))
    own_rounds = 2 * (e2e_rounds.DRIFT_LABEL_ROUNDS - 1) + 2 * (e2e_rounds.TOP_ROUNDS - 1)
    # no two collections share race seeds
    assert len(seeds) == 2 * e2e_rounds.ROUNDS * runs + own_rounds
    with pytest.raises(ValueError, match="e2mN"):
        dagger_collect.get_config("e2m0")


def _trained_config(stage):
    """A training stage's config as train.py parses it: its file, then its --config.* flags."""
    from absl import flags
    from ml_collections import config_flags

    argv = ["train.py", f"--config={ROOT / stage['config']}", *stage["args"]]
    values = flags.FlagValues()
    with pytest.MonkeyPatch.context() as patch:  # its overrides are read from sys.argv, as there
        patch.setattr(sys, "argv", argv)
        config_flags.DEFINE_config_file("config", flag_values=values)
        values(argv)
    return values.config


def _arg(stage, field):
    """The value of a training stage's --config.FIELD= flag (exactly one)."""
    [value] = [a.split("=", 1)[1] for a in stage["args"] if a.startswith(f"--config.{field}=")]
    return value


def test_the_fast_laps_rounds_keep_every_rollout_beside_the_coachs_best_quarter(monkeypatch):
    from configs.lighthouse import dagger_collect, e2e_rounds, e2e_top

    stages = experiment.load_stages("configs/lighthouse/e2e_top.py")
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    assert len(names) == len(by_name) and names[:2] == ["collect_hold_macro",
                                                        "collect_hold_macro_start"]
    for seed, model in e2e_top.COMMITTED_R1.items():  # the starts in the repository
        info = json.loads((ROOT / model / "model.json").read_text())
        assert info["name"] == f"DriftModel_e2e_r1_expert_s{seed}", model

    arg = _arg
    seeds = {}  # race seed -> the collection that drives it
    for stage in experiment.load_stages("configs/lighthouse/e2e_rounds.py") + stages:
        if stage["run"] == "collect" and stage["name"] not in seeds.values():
            for spec in collect.expand_schedule(load_config(stage["config"])):
                assert seeds.setdefault(spec.seed, stage["name"]) == stage["name"], spec.seed
    assert not set(seeds) & set(range(1234, 1254))  # never the protocol's races
    for seed in e2e_top.SEEDS:
        tail = f"_s{seed}" if seed else ""
        first = by_name[f"drift_top_c0{tail}"]
        assert arg(first, "init_from") == e2e_top.start(seed)
        assert arg(first, "data.store") == ",".join(e2e_top.COACH_STORES)
        assert arg(first, "data.top_fraction") == str(e2e_top.TOP_FRACTION)
        assert not any("top_exempt" in a for a in first["args"])
        round1 = by_name.get(f"drift_e2e_r1_expert{tail}")
        if seed in e2e_top.COMMITTED_R1:
            assert round1 is None  # not trained again
        else:  # its round-1 DriftModel is trained first, by e2e_rounds' recipe
            assert round1["workdir"] == e2e_top.start(seed)
            assert names.index(round1["name"]) < names.index(first["name"])
        assert f"drift_top_c{e2e_top.ROUNDS[seed] + 1}{tail}" not in by_name
        for n in range(1, e2e_top.ROUNDS[seed] + 1):
            train = by_name[f"drift_top_c{n}{tail}"]
            assert arg(train, "init_from") == e2e_top.workdir(n - 1, seed)
            mine = [f"data/closed_loop/{lane}_r{r}{tail}" for r in range(1, n + 1)
                    for lane in ("tcm", "tcx")]
            assert arg(train, "data.store").split(",") == [*e2e_top.COACH_STORES, *mine]
            assert arg(train, "data.top_exempt").split(",") == mine  # every rollout kept
            assert arg(train, "data.action_labels") == "expert_steer"
            assert arg(train, "seed") == str(seed) and arg(train, "train.steps") == "500"
            aw = by_name.get(f"drift_top_c{n}_aw{tail}")  # the same round, pieces weighted
            assert (aw is not None) == (n <= e2e_top.AW_ROUNDS[seed])
            if aw:
                assert aw["workdir"] == e2e_top.aw_workdir(n, seed) != train["workdir"]
                assert [a for a in aw["args"] if "top_" not in a and "advantage" not in a] == [
                    a for a in train["args"] if "top_" not in a]
                assert arg(aw, "data.advantage_horizon") == "80"
            tw = by_name.get(f"drift_top_c{n}_tw{tail}")  # the same round, weights on top
            assert (tw is not None) == (n in e2e_top.TW_ROUNDS[seed])
            if tw:
                assert tw["workdir"] == e2e_top.tw_workdir(n, seed) != train["workdir"]
                assert tw["args"] == [*train["args"], "--config.data.advantage_horizon=80",
                                      "--config.data.advantage_beta=2"]
            uw = by_name.get(f"drift_top_c{n}_uw{tail}")  # the same round, fast laps counted more
            assert (uw is not None) == (n in e2e_top.UW_ROUNDS[seed])
            if uw:
                assert uw["workdir"] == e2e_top.uw_workdir(n, seed) != train["workdir"]
                assert arg(train, "data.upweight") == "3"  # the recipe's, replaced
                assert [a for a in uw["args"] if "upweight" not in a] == [
                    a for a in train["args"] if "upweight" not in a]
                assert (arg(uw, "data.upweight_fraction"), arg(uw, "data.upweight")) == ("0.1", "10")
            for tag, (fraction, times) in e2e_top.FAST_WEIGHTS.items():  # its own fast laps
                fw = by_name.get(f"drift_top_c{n}_{tag}{tail}")
                assert (fw is not None) == (n in e2e_top.FW_ROUNDS[seed])
                if fw:
                    assert fw["workdir"] == e2e_top.fw_workdir(n, seed, tag) != train["workdir"]
                    assert [a for a in fw["args"] if "upweight" not in a] == [
                        a for a in train["args"] if "upweight" not in a]
                    assert arg(fw, "data.upweight_fraction") == f"{fraction:g}"
                    assert arg(fw, "data.upweight") == str(times)
                    assert arg(fw, "data.upweight_stores").split(",") == e2e_top.rollouts(n, seed)
            rs = by_name.get(f"drift_top_c{n}_rs{tail}")  # the finer return scale
            assert (rs is not None) == (n in e2e_top.RS_ROUNDS[seed])
            if rs:
                assert rs["workdir"] == e2e_top.rs_workdir(n, seed) != train["workdir"]
                assert rs["args"] == [*train["args"], f"--config.model.rtg_scale={e2e_top.RTG_SCALE:g}"]
            ss = by_name.get(f"drift_top_c{n}_ss{tail}")  # rs, and the drawn decisions' laps
            assert (ss is not None) == (n in e2e_top.SS_ROUNDS[seed])
            if ss:
                sampled = e2e_top.sampled(n, seed)
                assert sampled == f"data/closed_loop/tcs_r{n}{tail}"
                assert ss["workdir"] == e2e_top.ss_workdir(n, seed) != rs["workdir"]
                assert arg(ss, "data.store").split(",") == [*arg(train, "data.store").split(","),
                                                            sampled]
                assert arg(ss, "data.top_exempt").split(",") == [*e2e_top.rollouts(n, seed), sampled]
                assert arg(ss, "model.rtg_scale") == f"{e2e_top.RTG_SCALE:g}"
                assert arg(ss, "init_from") == arg(train, "init_from")
                assert names.index(f"collect_tcs_r{n}{tail}") < names.index(ss["name"])
                [group] = dagger_collect.get_config(f"tcs{n}{tail}").schedule
                assert group["learner"] == f"dt:{e2e_top.workdir(n - 1, seed)}"
                assert group["drift_sample"] and group["drift_band"] == dagger_collect.SAMPLE_BAND
                assert (group["hold_steps"], group["cooldown_steps"]) == (16, 6)
            ds = by_name.get(f"drift_top_c{n}_ds{tail}")  # ss at the recipe's return scale
            assert (ds is not None) == (n in e2e_top.DS_ROUNDS[seed])
            if ds:
                assert ds["args"] == [a for a in ss["args"] if "rtg_scale" not in a] != ss["args"]
            for lane in ("tcm", "tcx"):
                collection = f"collect_{lane}_r{n}{tail}"
                assert names.index(collection) < names.index(train["name"])
                config = dagger_collect.get_config(f"{lane}{n}{tail}")
                assert config.schedule[0]["learner"] == f"dt:{e2e_top.workdir(n - 1, seed)}"
                assert config.store == f"data/closed_loop/{lane}_r{n}{tail}"
        rows = by_name[f"eval_top_c{tail}"]["args"][1].split(",")
        wanted = [f"DriftModel_top_c0_s{seed}=dt:{e2e_top.workdir(0, seed)}#target=300#"]
        for n in range(1, e2e_top.ROUNDS[seed] + 1):
            wanted.append(f"DriftModel_top_c{n}_s{seed}=dt:{e2e_top.workdir(n, seed)}#target=300#")
            if n <= e2e_top.AW_ROUNDS[seed]:
                wanted.append(f"DriftModel_top_c{n}_aw_s{seed}="
                              f"dt:{e2e_top.aw_workdir(n, seed)}#target=300#")
            if n in e2e_top.TW_ROUNDS[seed]:
                wanted.append(f"DriftModel_top_c{n}_tw_s{seed}="
                              f"dt:{e2e_top.tw_workdir(n, seed)}#target=300#")
            if n in e2e_top.UW_ROUNDS[seed]:
                wanted.append(f"DriftModel_top_c{n}_uw_s{seed}="
                              f"dt:{e2e_top.uw_workdir(n, seed)}#target=300#")
            for tag in e2e_top.FAST_WEIGHTS if n in e2e_top.FW_ROUNDS[seed] else ():
                wanted.append(f"DriftModel_top_c{n}_{tag}_s{seed}="
                              f"dt:{e2e_top.fw_workdir(n, seed, tag)}#target=300#")
            for tag, where in (("rs", e2e_top.RS_ROUNDS), ("ss", e2e_top.SS_ROUNDS),
                               ("ds", e2e_top.DS_ROUNDS)):
                if n in where[seed]:  # FINAL_ROUND's ss: the final row
                    label = (f"DriftModel_final_s{seed}" if tag == "ss" and n == e2e_top.FINAL_ROUND
                             else f"DriftModel_top_c{n}_{tag}_s{seed}")
                    wanted.append(f"{label}=dt:{e2e_top.paths.CLOSED}/"
                                  f"drift_top_c{n}_{tag}{tail}#target=300#")
        assert len(rows) == 4 + len(wanted) and all(
            r.startswith(w) for r, w in zip(rows[4:], wanted, strict=True))
    screen = by_name["screen_top_c"]["args"]
    assert screen[screen.index("--base_seed") + 1] == "9000"
    assert all(f"dt:{e2e_top.workdir(n)}#" in screen[1] for n in range(e2e_top.ROUNDS[0] + 1))
    # A seed without a committed round-1 model trains its own first, by e2e_rounds' recipe.
    monkeypatch.setattr(e2e_top, "COMMITTED_R1", {0: e2e_top.COMMITTED_R1[0]})
    names = [s["name"] for s in e2e_top.stages()]
    assert e2e_top.start(2) == e2e_rounds.learner(1, 2) == f"{e2e_top.paths.CLOSED}/drift_e2e_r1_expert_s2"
    for before in ("drift_e2e_shipped_s2", "collect_e2m_r1_s2", "collect_e2x_r1_s2",
                   "drift_e2e_r1_expert_s2"):
        assert names.index("drift_top_c0_s1") < names.index(before) < names.index("drift_top_c0_s2")


def test_the_other_families_run_the_fast_laps_rounds_from_their_own_round_1_models(monkeypatch):
    """The FullModel and the BC control go through e2e_top.py's rounds like the DriftModel:
    their own round-1 model first (e2e_rounds' recipe, where none is committed), their outputs
    and return inputs in every training, their own rollouts and race seeds, their own rows."""
    from configs.lighthouse import dagger_collect, e2e_macro, e2e_rounds, e2e_top

    monkeypatch.setattr(e2e_top, "OTHER_ROUNDS", {"full": {0: 2}, "bc": {1: 1}})
    monkeypatch.setattr(e2e_top, "OTHER_SS_ROUNDS", {"full": {0: (2,)}})
    arg = _arg
    stages = e2e_top.stages()
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    assert len(names) == len(by_name)
    seeds = {}
    for stage in stages:
        if stage["run"] == "collect":
            for spec in collect.expand_schedule(load_config(stage["config"])):
                assert seeds.setdefault(spec.seed, stage["name"]) == stage["name"], spec.seed
    assert not set(seeds) & set(range(1234, 1254))
    for family, rounds in e2e_top.OTHER_ROUNDS.items():
        for seed, last in rounds.items():
            tail = f"_s{seed}" if seed else ""
            committed = e2e_top.OTHER_COMMITTED_R1.get(family, {}).get(seed)
            if committed:  # a start in the repository, of that family and seed: not trained again
                assert f"{family}_e2e_r1_expert{tail}" not in by_name
                info = json.loads((ROOT / committed / "model.json").read_text())
                assert info["name"] == f"{e2e_top.MODEL[family]}_e2e_r1_expert_s{seed}", committed
                start = dict(name=names[0], workdir=committed)
            else:  # nothing committed: its round-1 model is trained here first
                start = by_name[f"{family}_e2e_r1_expert{tail}"]
                assert start["workdir"] == e2e_rounds.learner(1, seed, family)
            assert e2e_top.start(seed, family) == start["workdir"]
            assert f"{family}_top_c{last + 1}{tail}" not in by_name
            lanes = e2e_top.FAMILY_LANES[family]
            assert lanes != e2e_top.LANES
            for n in range(last + 1):
                train = by_name[f"{family}_top_c{n}{tail}"]
                assert names.index(start["name"]) < names.index(train["name"])
                assert all(a in train["args"] for a in e2e_macro.FAMILY_ARGS[family])
                [init] = [a for a in train["args"] if a.startswith("--config.init_from=")]
                assert init.split("=", 1)[1] == (e2e_top.workdir(n - 1, seed, family) if n
                                                 else start["workdir"])
                [store] = [a for a in train["args"] if a.startswith("--config.data.store=")]
                mine = [f"data/closed_loop/{lane}_r{r}{tail}" for r in range(1, n + 1)
                        for lane in lanes]
                assert store.split("=", 1)[1].split(",") == [*e2e_top.COACH_STORES, *mine]
                for lane in lanes[:n and 2]:
                    config = dagger_collect.get_config(f"{lane}{n}{tail}")
                    assert config.schedule[0]["learner"] == f"dt:{e2e_top.workdir(n - 1, seed, family)}"
                    assert names.index(f"collect_{lane}_r{n}{tail}") < names.index(train["name"])
            rows = by_name[f"eval_{family}_top_c{tail}"]["args"][1].split(",")
            model = e2e_top.MODEL[family]
            drawn = e2e_top.OTHER_SS_ROUNDS.get(family, {}).get(seed, ())
            wanted = []
            for n in range(last + 1):
                wanted.append((f"{model}_top_c{n}_s{seed}", e2e_top.workdir(n, seed, family)))
                if n in drawn:  # the drawn decisions' variant, as the DriftModel's ss
                    ss = by_name[f"{family}_top_c{n}_ss{tail}"]
                    mine = [*e2e_top.rollouts(n, seed, family), e2e_top.sampled(n, seed, family)]
                    assert e2e_top.sampled(n, seed, family) == f"data/closed_loop/fcs_r{n}{tail}"
                    assert arg(ss, "data.store").split(",") == [*e2e_top.COACH_STORES, *mine]
                    assert arg(ss, "data.top_exempt").split(",") == mine
                    assert arg(ss, "model.rtg_scale") == f"{e2e_top.RTG_SCALE:g}"
                    assert all(a in ss["args"] for a in e2e_macro.FAMILY_ARGS[family])
                    [group] = dagger_collect.get_config(f"fcs{n}{tail}").schedule
                    assert group["learner"] == f"dt:{e2e_top.workdir(n - 1, seed, family)}"
                    assert group["drift_sample"] and group["drift_band"] > 0
                    assert names.index(f"collect_fcs_r{n}{tail}") < names.index(ss["name"])
                    wanted.append((f"{model}_top_c{n}_ss_s{seed}", ss["workdir"]))
            assert [r.split("=", 1)[0] for r in rows[4:]] == [w[0] for w in wanted]
            assert all(f"dt:{w[1]}#" in r for w, r in zip(wanted, rows[4:], strict=True))


def test_session_32s_fullmodel_variants_change_one_thing_each_of_the_final_round():
    """e2e_top.py's dl, dm and s60 variants of the FullModel's final round: the ss training with
    the coach's drift decisions as labels (dl), from the DriftModel's final model of that seed
    (dm), or with a second batch of drawn-decision laps (s60), everything else as the ss
    training; after the data they need; evaluations of their rows beside the coaches."""
    from configs.lighthouse import dagger_collect, e2e_top

    stages = experiment.load_stages("configs/lighthouse/e2e_top.py")
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    assert len(names) == len(by_name)
    n = e2e_top.FINAL_ROUND
    wanted = []
    for seed in (0, 1, 2):
        tail = f"_s{seed}" if seed else ""
        ss = by_name[f"fulla_top_c{n}_ss{tail}"]
        dl, dm = by_name[f"fulla_top_c{n}_dl{tail}"], by_name[f"fulla_top_c{n}_dm{tail}"]
        assert len({ss["workdir"], dl["workdir"], dm["workdir"]}) == 3
        assert _arg(ss, "data.action_labels") == "expert_steer"
        assert _arg(dl, "data.action_labels") == "expert_steer_drift"
        assert sorted(a for a in dl["args"] if "action_labels" not in a) == sorted(
            a for a in ss["args"] if "action_labels" not in a)
        assert _arg(dm, "init_from") == e2e_top.ss_workdir(n, seed) != _arg(ss, "init_from")
        assert _arg(dm, "init_from") == f"runs/closed_loop/drift_top_c{n}_ss{tail}"
        assert sorted(a for a in dm["args"] if "init_from" not in a) == sorted(
            a for a in ss["args"] if "init_from" not in a)
        config = _trained_config(dm)  # a FullModel: the throttle is learnt, as a decision
        assert tuple(config.model.predict) == ("steer", "acceleration", "drift")
        assert config.model.acceleration_threshold == 0.5
        for variant in (dl, dm):  # after the drawn-decision laps they train on, and the start
            assert names.index(f"collect_fas_r{n}{tail}") < names.index(variant["name"])
            assert names.index(f"drift_top_c{n}_ss{tail}") < names.index(variant["name"])
        wanted += [(f"FullModel_acc_top_c{n}_dl_s{seed}", dl["workdir"])]
    wanted += [(f"FullModel_acc_top_c{n}_dm_s{seed}", e2e_top.dm_workdir(seed)) for seed in (0, 1, 2)]
    evaluation = by_name["eval_session32"]
    rows = evaluation["args"][1].split(",")
    assert rows[:4] == ["coach", "coach_drift", "ai", "coach_macro"]
    assert [r.split("=", 1)[0] for r in rows[4:]] == [w[0] for w in wanted]
    assert all(r.split("=", 1)[1].startswith(f"dt:{w[1]}#target=300#hold=16")
               for w, r in zip(wanted, rows[4:], strict=True))
    assert all(names.index(f"fulla_top_c{n}_{v}{t}") < names.index("eval_session32")
               for v in ("dl", "dm") for t in ("", "_s1", "_s2"))
    # s60: train_ss with a second batch of 30 drawn-decision laps (other race seeds) beside it
    rows = by_name["eval_session32_drawn"]["args"][1].split(",")
    assert rows[:4] == ["coach", "coach_drift", "ai", "coach_macro"]
    seeds = {}
    for seed in (0, 1, 2):
        tail = f"_s{seed}" if seed else ""
        ss, s60 = by_name[f"fulla_top_c{n}_ss{tail}"], by_name[f"fulla_top_c{n}_s60{tail}"]
        more = f"data/closed_loop/fat_r{n}{tail}"
        assert _arg(s60, "data.store").split(",") == [*_arg(ss, "data.store").split(","), more]
        assert _arg(s60, "data.top_exempt").split(",") == [*_arg(ss, "data.top_exempt").split(","),
                                                           more]
        assert sorted(a for a in s60["args"] if "data.store" not in a and "top_exempt" not in a) == \
            sorted(a for a in ss["args"] if "data.store" not in a and "top_exempt" not in a)
        assert names.index(f"collect_fat_r{n}{tail}") < names.index(s60["name"]) < names.index(
            "eval_session32_drawn")
        drawn, again = (dagger_collect.get_config(f"{lane}{n}{tail}") for lane in ("fas", "fat"))
        assert again.store == more != drawn.store
        assert again.schedule == drawn.schedule  # the same driver, other race seeds
        for config in (drawn, again):
            for spec in collect.expand_schedule(config):
                assert seeds.setdefault(spec.seed, config.store) == config.store, spec.seed
        assert rows[4 + seed].startswith(f"FullModel_acc_top_c{n}_s60_s{seed}="
                                         f"dt:{s60['workdir']}#target=300#hold=16")
    assert len(rows) == 7 and not set(seeds) & set(range(1234, 1254))


def test_the_nodrift_lane_runs_the_final_recipe_steer_only_with_the_no_drift_coach():
    """nodrift_top.py: the DriftModel's final recipe for the NoDriftModel. Every training
    learns steer alone from the one before, on the no-drift coach's laps and its own rollouts
    (kept whatever their return); the no-drift coach labels every rollout, whose race seeds
    are its own; the rows name the final round NoDriftModel_final_sS."""
    from configs.lighthouse import dagger_collect, e2e_top, nodrift_top

    stages = experiment.load_stages(ROOT / "configs/lighthouse/nodrift_top.py")
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    assert len(names) == len(by_name) and names[0] == "collect_nodrift"
    seeds = {}
    for stage in [*stages, *e2e_top.stages()]:
        if stage["run"] == "collect":
            for spec in collect.expand_schedule(load_config(stage["config"])):
                assert seeds.setdefault(spec.seed, stage["name"]) == stage["name"], spec.seed
    assert not set(seeds) & set(range(1234, 1254))
    for seed in nodrift_top.SEEDS:
        tail = f"_s{seed}" if seed else ""
        chain = [f"nodrift_e2e_shipped{tail}", f"nodrift_e2e_r1_expert{tail}",
                 *(f"nodrift_top_c{n}{tail}" for n in range(nodrift_top.ROUNDS + 1))]
        starts = [nodrift_top.INIT, *(by_name[c]["workdir"] for c in chain[:-1])]
        for n, (name, start) in enumerate(zip(chain, starts, strict=True)):
            train = by_name[name]
            config = _trained_config(train)
            assert config.model.predict == ("steer",)
            assert config.model.fixed_actions["drift"] == 0 and config.model.fixed_actions[
                "acceleration"] == 1
            assert config.init_from == start and not config.model.frozen_encoder
            assert config.model.context_length == 60 and config.data.action_labels == "expert_steer"
            stores = config.data.store.split(",")
            assert stores[0] == "data/lighthouse_nodrift"
            top = n - 2  # the top rounds: the coach's best quarter, every rollout kept
            mine = nodrift_top.rollouts(nodrift_top.TOP_LANES, range(1, top + 1), seed)
            if top >= 0:
                assert config.data.top_fraction == nodrift_top.TOP_FRACTION
                assert stores[1:] == mine and config.data.top_exempt == ",".join(mine)
            elif n == 1:
                assert stores[1:] == nodrift_top.rollouts(nodrift_top.ROUND1_LANES, (1,), seed)
            else:
                assert stores == ["data/lighthouse_nodrift"]
            for lane in (nodrift_top.ROUND1_LANES if n == 1 else nodrift_top.TOP_LANES
                         if top >= 1 else ()):
                r = 1 if n == 1 else top
                [group] = dagger_collect.get_config(f"{lane}{r}{tail}").schedule
                assert group["learner"] == f"dt:{starts[n]}" and group["beta"] == 0
                assert group["drift"] is False and group["hold_steps"] == 0
                assert ("steer_noise" in group) == lane.endswith("x")
                assert names.index(f"collect_{lane}_r{r}{tail}") < names.index(name)
        rows = by_name[f"eval_nodrift_top{tail}"]["args"][1].split(",")
        assert rows[:3] == ["coach", "coach_drift", "ai"]
        assert rows[-1] == (f"NoDriftModel_final_s{seed}=dt:{by_name[chain[-1]]['workdir']}"
                            f"#target={nodrift_top.PICKED:g}")
        assert [r.split("=", 1)[0] for r in rows[3:-1]] == [
            f"NoDriftModel_e2e_shipped_s{seed}", f"NoDriftModel_e2e_r1_expert_s{seed}",
            *(f"NoDriftModel_top_c{n}_s{seed}" for n in range(nodrift_top.ROUNDS))]
    with pytest.raises(ValueError, match="N >= 1"):
        dagger_collect.get_config("ncm0")


def test_the_macro_recipes_train_each_family_and_seed_alike():
    """The other macro recipes' data and stores; DriftModel, FullModel and BC of each seed of
    the final recipe: the same data, steps, start and seed; BC differs from the FullModel in
    its return inputs only; the rows carry the names the issue's check reads, and drive with
    the macro."""
    from configs.lighthouse import dt

    stages = {s["name"]: s for s in experiment.load_stages(ROOT / EXPERIMENTS[0])}
    eval_seeds = set(range(1234, 1234 + 20))
    for store in ("collect_hold_macro", "collect_hold_macro_start"):
        data = collect.expand_schedule(load_config(stages[store]["config"]))
        assert {(s.drift_hold, s.drift_hold_min, s.drift_cooldown) for s in data} == {
            (dt.MACRO[0], dt.MACRO[0], dt.MACRO[1])}
        assert not {s.seed for s in data} & eval_seeds
    start = collect.expand_schedule(load_config(stages["collect_hold_macro_start"]["config"]))
    assert {s.perturb_max_steps for s in start} == {15}
    first = load_config(stages["drift_start_s0"]["config"])
    assert first.data.store == "data/lighthouse_hold_macro,data/lighthouse_hold_macro_start"
    assert first.data.drift_onset_weight == 0
    onset = load_config(stages["drift_onset_s0"]["config"])
    assert onset.data.store.split(",") == list(dt.RECIPES["onset"][0])
    assert onset.data.drift_onset_weight == dt.ONSET_WEIGHT > 0
    for recipe in dt.RECIPES:
        assert f"DriftModel_{recipe}_s0=dt:runs/closed_loop/drift_{recipe}_s0#" in stages[
            f"eval_drift_{recipe}_s0"]["args"][1]
    # The aim recipe: the start recipe's data with an aim head, played both ways.
    aim = load_config(stages["drift_aim_s0"]["config"])
    assert aim.model.aim_head and not first.model.aim_head
    assert aim.data.store == first.data.store and aim.train.steps == first.train.steps
    rows = stages["eval_drift_aim_s0"]["args"][1].split(",")
    assert [r.split("=", 1)[0] for r in rows if "drift_aim_s0" in r] == [
        "DriftModel_aim_s0", "DriftModel_aimrule_s0"]
    assert "#drift_from_aim=1" in rows[-1] and "#drift_from_aim" not in rows[-2]
    # The final recipe: the macro lane's round 0, per family and seed.
    configs = {}
    for family in dt.FINAL_FAMILIES:
        for seed in stages_module.FINAL_SEEDS:
            name = f"{family}_macro" + (f"_s{seed}" if seed else "")
            stage = stages[name]
            assert stage["workdir"] == dt.final_workdir(family, seed)
            config = configs[family, seed] = load_config(stage["config"])
            assert config.seed == config.data.shuffle_seed == seed
            assert config.init_from == "results/lighthouse/model" and config.train.steps == 2000
            assert config.data.store == "data/lighthouse_hold,data/lighthouse_hold_focus"
            assert config.data.action_labels == "executed"
            controllers = stages[f"eval_{family}_final_s{seed}"]["args"][1].split(",")
            row = controllers[-1]
            assert row.startswith(f"{dt.FINAL_ROWS[family]}_final14_s{seed}=dt:{stage['workdir']}#")
            assert row.endswith(f"#hold={dt.MACRO[0]}#cooldown={dt.MACRO[1]}")
            assert "coach_macro" in controllers and row in stages["eval_all"]["args"][1]
    for seed in stages_module.FINAL_SEEDS:
        drift, full, bc = (configs[f, seed] for f in dt.FINAL_FAMILIES)
        assert drift.model.predict == ("steer", "drift") and drift.model.condition_on_return
        assert full.model.predict == ("steer", "acceleration", "drift")
        assert full.model.condition_on_return and not bc.model.condition_on_return
        bc.model.condition_on_return = True
        assert bc.to_dict() == full.to_dict()  # the control: nothing else differs
    for bad in ("drift_onset_x", "bcx_onset", "full_start_s", "drift_final_s0", "bc_macro1"):
        with pytest.raises(ValueError, match="unknown DT stage"):
            load_config(f"configs/lighthouse/dt.py:{bad}")
    # The soft-steering lane's names (drift_s<N>) are not a recipe's.
    assert load_config("configs/lighthouse/dt.py:drift_s1").data.drift_onset_weight == 0


def test_cli_lists_dry_runs_and_refuses_unknown_stages():
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "jaxkart.experiment", *a], cwd=ROOT, capture_output=True,
        text=True, timeout=120)
    listed = run(EXPERIMENTS[0], "--list")
    assert listed.returncode == 0 and "planner_r1" in listed.stdout
    dry = run(EXPERIMENTS[0], "--dry_run", "planner_r1", "eval_planner_r1")
    assert dry.returncode == 0
    lines = dry.stdout.strip().splitlines()
    assert lines[0].startswith("python train.py --config configs/lighthouse/planner.py:dagger1")
    assert lines[1].startswith("python evaluate.py --controllers")
    bad = run(EXPERIMENTS[0], "no_such_stage")
    assert bad.returncode == 2 and "unknown stage(s) no_such_stage" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    missing = run("configs/lighthouse/nope.py")
    assert missing.returncode == 2 and "no experiment file" in missing.stderr


def test_a_stage_held_by_another_run_is_waited_for(tmp_path, monkeypatch):
    monkeypatch.setattr(experiment, "LOCK_DIR", tmp_path / "locks")
    stage = dict(name="x", run="train", workdir="runs/x", config="c.py")
    order = []
    first = experiment.hold_lock(stage)

    def second():
        with experiment.hold_lock(stage):
            order.append("second")

    thread = threading.Thread(target=second)
    thread.start()
    time.sleep(0.3)
    order.append("first done")
    first.close()
    thread.join(timeout=10)
    assert order == ["first done", "second"]
    # Different workdirs do not wait for each other.
    other = dict(stage, workdir="runs/y")
    assert experiment.lock_key(other) != experiment.lock_key(stage)


def test_action_labels_pick_the_coach_labels_on_closed_loop_episodes(tmp_path):
    from conftest import write_synthetic_store

    from jaxkart import episode_store, input_pipeline

    store = write_synthetic_store(tmp_path / "s", num_episodes=2, min_steps=8, max_steps=8)
    # A closed-loop episode: the coach's labels differ from the executed actions.
    executed = np.zeros((8, 4), np.float32)
    expert = np.stack([np.linspace(-1, 1, 8), np.ones(8), np.ones(8), np.zeros(8)],
                      1).astype(np.float32)
    arrays = dict(images=np.zeros((8, 96, 128, 3), np.uint8),
                  velocity=np.zeros((8, 3), np.float32), rotation=np.zeros((8, 4), np.float32),
                  actions=executed, rewards=np.ones(8, np.float32),
                  aim_points=np.zeros((8, 2), np.float32), expert_actions=expert,
                  expert_acted=np.zeros(8, np.uint8))
    episode_store.write_episode(store, "episode_00009", arrays, {"drift": True, "return": 8.0})
    refs = input_pipeline.list_episodes(str(store))
    ref = [r for r in refs if r.name == "episode_00009"]
    coach_ref = [r for r in refs if r.name != "episode_00009"][:1]
    for labels, want in (("executed", executed), ("expert", expert)):
        source = input_pipeline.SequenceSource(ref, [(0, 0, 8)], 8, action_labels=labels)
        example = source[0]
        np.testing.assert_array_equal(example["actions"], executed)  # the context: executed
        np.testing.assert_array_equal(example.get("target_actions", example["actions"]), want)
    steer_only = input_pipeline.SequenceSource(ref, [(0, 0, 8)], 8,
                                               action_labels="expert_steer")[0]
    np.testing.assert_array_equal(steer_only["target_actions"][:, 0], expert[:, 0])
    np.testing.assert_array_equal(steer_only["target_actions"][:, 1:], executed[:, 1:])
    steer_drift = input_pipeline.SequenceSource(ref, [(0, 0, 8)], 8,
                                                action_labels="expert_steer_drift")[0]
    np.testing.assert_array_equal(steer_drift["target_actions"][:, [0, 2]], expert[:, [0, 2]])
    np.testing.assert_array_equal(steer_drift["target_actions"][:, [1, 3]], executed[:, [1, 3]])
    # A coach episode (no labels stored): its own actions are the targets.
    coach = input_pipeline.SequenceSource(coach_ref, [(0, 0, 8)], 8, action_labels="expert")[0]
    np.testing.assert_array_equal(coach["target_actions"], coach["actions"])
    with pytest.raises(input_pipeline.DataError, match="action_labels"):
        input_pipeline.SequenceSource(ref, [(0, 0, 8)], 8, action_labels="nope")


def test_dt_loss_uses_the_target_actions():
    import jax.numpy as jnp

    outputs = {"steer": jnp.zeros((1, 4)), "acceleration": jnp.zeros((1, 4)),
               "drift_logit": jnp.zeros((1, 4)), "brake_logit": jnp.zeros((1, 4))}
    batch = {"actions": jnp.zeros((1, 4, 4)), "mask": jnp.ones((1, 4), bool)}
    plain, _ = training.dt_loss_sums(outputs, batch, ("steer",))
    labelled, _ = training.dt_loss_sums(
        outputs, dict(batch, target_actions=jnp.ones((1, 4, 4))), ("steer",))
    assert float(plain["steer"]) == 0.0 and float(labelled["steer"]) == 4.0


@pytest.mark.parametrize("family,base,model,lanes", [("fulla", "full", "FullModel", "fam fax fas"),
                                                     ("bca", "bc", "BC", "bam bax bas")])
def test_the_acceleration_decision_lanes_are_their_base_lanes_with_one_flag(family, base, model,
                                                                            lanes):
    """e2e_top's "fulla" ("bca"): the FullModel's (BC control's) lane with
    model.acceleration_threshold in every training (so its rollouts and rows decide the
    throttle), from the base family's round-1 models (trained once per seed), its own stores
    and race seeds; its FINAL_ROUND ss rows are the issue's <Model>_final_sS, and the base
    lane's of the same round <Model>_top_c3_ss_sS."""
    from configs.lighthouse import dagger_collect, e2e_macro, e2e_rounds, e2e_top

    stages = e2e_top.stages()
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    assert len(names) == len(by_name)
    flag = f"--config.model.acceleration_threshold={e2e_top.ACCELERATION_THRESHOLD:g}"
    final = e2e_top.FINAL_ROUND
    moving, noisy, drawn = lanes.split()
    for seed, last in e2e_top.OTHER_ROUNDS[family].items():
        tail = f"_s{seed}" if seed else ""
        assert e2e_top.start(seed, family) == e2e_top.start(seed, base)
        if seed not in e2e_top.OTHER_COMMITTED_R1[base]:  # the base lane's round 1, once
            r1 = f"{base}_e2e_r1_expert{tail}"
            assert e2e_top.start(seed, family) == e2e_rounds.learner(1, seed, base)
            assert names.index(r1) < names.index(f"{family}_top_c0{tail}")
        for n in range(last + 1):
            mine, theirs = by_name[f"{family}_top_c{n}{tail}"], by_name[f"{base}_top_c{n}{tail}"]
            assert flag in mine["args"] and flag not in theirs["args"]
            assert all(a in mine["args"] for a in e2e_macro.FAMILY_ARGS[base])
            assert _arg(mine, "init_from") == (e2e_top.workdir(n - 1, seed, family) if n
                                               else e2e_top.start(seed, base))
            assert f"{moving}_r" in _arg(mine, "data.store") or n == 0
            assert f"{e2e_top.FAMILY_LANES[base][0]}_r" not in _arg(mine, "data.store")
            # the same recipe otherwise
            strip = [a for a in mine["args"] if a != flag and not a.startswith(
                ("--config.data.store=", "--config.init_from=", "--config.data.top_exempt="))]
            assert strip == [a for a in theirs["args"] if not a.startswith(
                ("--config.data.store=", "--config.init_from=", "--config.data.top_exempt="))]
            for lane in (moving, noisy) if n else ():
                config = dagger_collect.get_config(f"{lane}{n}{tail}")
                assert config.schedule[0]["learner"] == f"dt:{e2e_top.workdir(n - 1, seed, family)}"
                assert config.store == f"data/closed_loop/{lane}_r{n}{tail}"
        [group] = dagger_collect.get_config(f"{drawn}{final}{tail}").schedule
        assert group["drift_sample"]
        assert group["learner"].endswith(f"{family}_top_c{final - 1}{tail}")
        rows = by_name[f"eval_{family}_top_c{tail}"]["args"][1]
        ss = f"=dt:runs/closed_loop/{family}_top_c{final}_ss{tail}#"
        if family in e2e_top.FINAL_ROWS:  # a later variant carries the rows
            assert f"{e2e_top.ROW_STEM[family]}_top_c{final}_ss_s{seed}{ss}" in rows
            assert f"{model}_final_s" not in rows
        else:
            assert f"{model}_final_s{seed}{ss}" in rows
        assert f"{model}_acc_top_c0_s{seed}=dt:runs/closed_loop/{family}_top_c0{tail}#" in rows
        theirs = by_name[f"eval_{base}_top_c{tail}"]["args"][1]
        assert f"{model}_top_c{final}_ss_s{seed}=dt:runs/closed_loop/{base}_top_c{final}_ss{tail}#" in theirs
        assert f"{model}_final_s" not in theirs
    seeds = {}  # every collection of the file on race seeds of its own, none the protocol's
    for stage in stages:
        if stage["run"] == "collect":
            for spec in collect.expand_schedule(load_config(stage["config"])):
                assert seeds.setdefault(spec.seed, stage["name"]) == stage["name"], spec.seed
    assert not set(seeds) & set(range(1234, 1254))


def test_session_33s_fullmodel_learns_its_throttle_alone_on_the_driftmodels_final_model():
    """e2e_top.py's ho variant: session 32's dm training (the FullModel's final-round data from
    DriftModel_final_sS) with the action head's acceleration column the only weights that
    learn and the throttle input hidden at 1, as the DriftModel saw it; then one evaluation of
    its three seeds' rows beside the coaches; and hl, the same at a read-out's learning rate
    and steps, with its own evaluation after it."""
    from configs.lighthouse import e2e_top

    stages = experiment.load_stages("configs/lighthouse/e2e_top.py")
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    n = e2e_top.FINAL_ROUND
    for seed in (0, 1, 2):
        tail = f"_s{seed}" if seed else ""
        dm, ho = by_name[f"fulla_top_c{n}_dm{tail}"], by_name[f"fulla_top_c{n}_ho{tail}"]
        assert ho["workdir"] == e2e_top.ho_workdir(seed) != dm["workdir"]
        assert ho["args"] == [*dm["args"], *e2e_top._HEAD_ONLY]
        assert _arg(ho, "init_from") == f"runs/closed_loop/drift_top_c{n}_ss{tail}"
        config = _trained_config(ho)
        training.validate_config(config)
        assert tuple(config.train.only_outputs) == ("acceleration",)
        assert tuple(config.model.hidden_action_inputs) == ("acceleration",)
        assert tuple(config.model.predict) == ("steer", "acceleration", "drift")
        assert config.model.acceleration_threshold == 0.5
        assert names.index(f"drift_top_c{n}_ss{tail}") < names.index(ho["name"])
        assert names.index(f"collect_fas_r{n}{tail}") < names.index(ho["name"])
        assert names.index(ho["name"]) < names.index("eval_session33")
        # hl: ho at a read-out's learning rate and steps, nothing else changed
        hl = by_name[f"fulla_top_c{n}_hl{tail}"]
        assert hl["workdir"] == e2e_top.hl_workdir(seed) not in (ho["workdir"], dm["workdir"])
        changed = ("--config.optim.learning_rate=", "--config.train.steps=")
        assert [a for a in hl["args"] if not a.startswith(changed)] == [
            a for a in ho["args"] if not a.startswith(changed)]
        assert (float(_arg(hl, "optim.learning_rate")), int(_arg(hl, "train.steps"))) == \
            e2e_top.HEAD_LR
        assert float(_arg(ho, "optim.learning_rate")) < e2e_top.HEAD_LR[0]
        assert names.index("eval_session33") < names.index(hl["name"]) < names.index(
            "eval_session33_hl")
    for evaluation, tag in (("eval_session33", "ho"), ("eval_session33_hl", "hl")):
        rows = by_name[evaluation]["args"][1].split(",")
        assert rows[:4] == ["coach", "coach_drift", "ai", "coach_macro"]
        mine = [(f"FullModel_acc_top_c{n}_{tag}_s{seed}",
                 (e2e_top.ho_workdir if tag == "ho" else e2e_top.hl_workdir)(seed))
                for seed in (0, 1, 2)]
        assert [r.split("=", 1)[0] for r in rows[4:7]] == [w[0] for w in mine]
        assert all(r.split("=", 1)[1].startswith(f"dt:{w[1]}#target=300#hold=16")
                   and "acceleration_threshold" not in r
                   for w, r in zip(mine, rows[4:7], strict=True))
    # The FullModel rows are hl's at the threshold picked off the protocol, played beside
    # hl at the recipe's 0.5, and named by no other evaluation.
    assert rows[7:] == [f"FullModel_final_s{seed}=dt:{e2e_top.hl_workdir(seed)}#target=300#hold=16"
                        f"#cooldown=6#acceleration_threshold=0.3" for seed in (0, 1, 2)]
    assert e2e_top.HL_THRESHOLD == 0.3 < e2e_top.ACCELERATION_THRESHOLD
    named = [r.split("=", 1)[0] for stage in stages if stage["run"] == "evaluate"
             for r in stage["args"][1].split(",") if r.startswith("FullModel_final_s")]
    assert named == [f"FullModel_final_s{seed}" for seed in (0, 1, 2)]


def test_session_33s_dd_variant_adds_the_driftmodels_final_laps_to_the_dm_training():
    """e2e_top.py's dd variant: session 32's dm training with 30 laps of DriftModel_final_sS
    and 30 with steering noise (dagger_collect.py's dfm4/dfx4, race seeds of their own) kept
    beside its data; collected before it trains; one evaluation of its rows."""
    from configs.lighthouse import dagger_collect, e2e_top

    stages = experiment.load_stages("configs/lighthouse/e2e_top.py")
    names, by_name = [s["name"] for s in stages], {s["name"]: s for s in stages}
    n = e2e_top.FINAL_ROUND
    race_seeds = {}
    for seed in (0, 1, 2):
        tail = f"_s{seed}" if seed else ""
        dm, dd = by_name[f"fulla_top_c{n}_dm{tail}"], by_name[f"fulla_top_c{n}_dd{tail}"]
        theirs = [f"data/closed_loop/dfm_r{n + 1}{tail}", f"data/closed_loop/dfx_r{n + 1}{tail}"]
        for field in ("data.store", "data.top_exempt"):
            assert _arg(dd, field).split(",") == [*_arg(dm, field).split(","), *theirs]
        assert sorted(a for a in dd["args"] if "data.store" not in a and "top_exempt" not in a) \
            == sorted(a for a in dm["args"] if "data.store" not in a and "top_exempt" not in a)
        assert _arg(dd, "init_from") == f"runs/closed_loop/drift_top_c{n}_ss{tail}"
        for lane, store in zip(("dfm", "dfx"), theirs, strict=True):
            config = dagger_collect.get_config(f"{lane}{n + 1}{tail}")
            [spec] = config.schedule
            assert config.store == store and spec["beta"] == 0.0
            assert spec["learner"] == f"dt:runs/closed_loop/drift_top_c{n}_ss{tail}"
            assert ("steer_noise" in spec) == (lane == "dfx")
            race_seeds[store] = set(range(config.base_seed, config.base_seed + spec["episodes"]))
            assert names.index(f"drift_top_c{n}_ss{tail}") < names.index(
                f"collect_{lane}_r{n + 1}{tail}") < names.index(dd["name"])
        assert names.index(dd["name"]) < names.index("eval_session33_dd")
    seeds = [s for r in race_seeds.values() for s in r]
    assert len(seeds) == len(set(seeds)) == 180 and min(seeds) > 3_130_000  # past every lane's
    with pytest.raises(ValueError, match="round 4 only"):
        e2e_top.final_driver(2)
    rows = by_name["eval_session33_dd"]["args"][1].split(",")
    assert rows[:4] == ["coach", "coach_drift", "ai", "coach_macro"]
    assert [r.split("=", 1)[0] for r in rows[4:]] == [
        f"FullModel_acc_top_c{n}_dd_s{seed}" for seed in (0, 1, 2)]
    assert all(r.split("=", 1)[1].startswith(f"dt:{e2e_top.dd_workdir(seed)}#target=300#hold=16")
               for seed, r in zip((0, 1, 2), rows[4:], strict=True))


def test_a_stage_whose_skip_if_path_exists_does_not_run(tmp_path, monkeypatch):
    monkeypatch.setattr(experiment, "LOCK_DIR", tmp_path / "locks")
    monkeypatch.setattr(experiment, "TIMES_FILE", tmp_path / "times.jsonl")
    monkeypatch.setattr(experiment, "ROOT", tmp_path)
    (tmp_path / "exported").mkdir()
    plan = tmp_path / "plan.py"
    plan.write_text(
        "def stages():\n"
        "    return [dict(name='done', run='report', module='jaxkart.x', skip_if='exported'),\n"
        "            dict(name='todo', run='report', module='jaxkart.y', skip_if='missing'),\n"
        "            dict(name='plain', run='report', module='jaxkart.z')]\n")
    ran = []
    monkeypatch.setattr(experiment.subprocess, "call", lambda cmd, cwd: ran.append(cmd[2]) or 0)
    assert experiment.main([str(plan)]) == 0
    assert ran == ["jaxkart.y", "jaxkart.z"]
    plan.write_text("def stages():\n"
                    "    return [dict(name='a', run='report', module='jaxkart.x', skip_if=1)]\n")
    with pytest.raises(experiment.ExperimentError, match="skip_if must be a path"):
        experiment.load_stages(plan)
