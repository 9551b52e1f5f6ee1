"""The paper's experiment on lighthouse, sized for a 2-core CPU: the coach's data, the encoders,
every Decision Transformer and BC variant of sessions 1-6, and one evaluation of them all.

    python -m jaxkart.experiment configs/lighthouse/paper.py               # every stage
    python -m jaxkart.experiment configs/lighthouse/paper.py full bc eval  # only these
    python -m jaxkart.experiment configs/lighthouse/paper.py --dry_run     # the commands
    bash scripts/paper_results.sh      # then: its tables, plots and curves into results/

Every stage is the project's own config file with command-line overrides, the commands that
scripts/paper_experiment.sh ran (tests/test_experiment_script.py holds them). Each resumes
where it stopped: rerun the same command after a kill.

Sizes come from the environment, as they did for the script: JAXKART_AE_STEPS (2000),
JAXKART_PLANNER_STEPS (1500), JAXKART_PLANNER_STEER_STEPS (750), JAXKART_DT_STEPS (800),
JAXKART_DT_LONG_STEPS (3000: the *_long and K=60 stages), JAXKART_DT_XL_STEPS (8000: drift_xl,
drift_k60_xl), JAXKART_DT_FT_STEPS (1500: drift_k60_ft), JAXKART_DT_E2E_STEPS (800: the e2e
stages), JAXKART_DT_E2E_LONG_STEPS (1200: drift_k60_e2e_mix10), JAXKART_DT_DRIFTON_STEPS (600:
the drifton stages), JAXKART_EVAL_RUNS (20); JAXKART_PAPER_RUNS (runs/paper) holds the
workdirs, JAXKART_DT_ENCODER (runs/paper/planner_steer) is every DT's image encoder.
"""

import os

from configs.lighthouse import paths


def _env(name: str, default) -> str:
    return os.environ.get(f"JAXKART_{name}", str(default))


R = _env("PAPER_RUNS", paths.RUNS)
PAPER, NODRIFT = paths.PAPER, paths.NODRIFT
AE_STEPS = _env("AE_STEPS", 2000)
PLANNER_STEPS = _env("PLANNER_STEPS", 1500)
PLANNER_STEER_STEPS = _env("PLANNER_STEER_STEPS", 750)
DT_STEPS = _env("DT_STEPS", 800)
DT_LONG_STEPS = _env("DT_LONG_STEPS", 3000)
DT_XL_STEPS = _env("DT_XL_STEPS", 8000)
EVAL_RUNS = _env("EVAL_RUNS", 20)

# The image encoder of every Decision Transformer (and BC): the steer-weighted planner's (trained
# on the exact aim points of the collected frames, from the autoencoder's), frozen.
# JAXKART_DT_ENCODER=runs/paper/ae_rgb gives the paper's autoencoder encoder instead (frozen, it
# did not drive: see the README).
ENCODER = _env("DT_ENCODER", f"{R}/planner_steer")

AE = [f"--config.data.store={PAPER}", f"--config.train.steps={AE_STEPS}",
      "--config.train.eval_every=500", "--config.train.checkpoint_every=250",
      "--config.train.max_eval_batches=50", "--config.train.progress_bar=False"]
PLANNER = [f"--config.data.store={PAPER}", "--config.optim.warmup_steps=100",
           "--config.train.eval_every=250", "--config.train.checkpoint_every=250",
           "--config.train.max_eval_batches=50", "--config.train.progress_bar=False"]
# Every Decision Transformer: the encoder frozen (embeddings computed once, shared by the runs),
# K=20 step windows (the original DT's), 32 windows per step; best checkpoint by validation loss.
DT = ["--config.model.frozen_encoder=True", "--config.data.window=sliding",
      "--config.model.context_length=20", "--config.data.batch_size=32",
      "--config.optim.learning_rate=3e-4", "--config.optim.warmup_steps=100",
      "--config.optim.schedule=cosine", "--config.optim.end_learning_rate_fraction=0.1",
      f"--config.train.steps={DT_STEPS}", "--config.train.eval_every=200",
      "--config.train.checkpoint_every=200", "--config.train.max_eval_batches=40",
      "--config.train.progress_bar=False", f"--config.embedding_cache={R}/embeddings"]
# Variants trained longer or with more context (a later flag overrides an earlier one).
LONG = [f"--config.train.steps={DT_LONG_STEPS}"]
XL = [f"--config.train.steps={DT_XL_STEPS}", "--config.train.eval_every=500",
      "--config.train.checkpoint_every=500"]
K60 = ["--config.model.context_length=60"]  # 60-step windows (3x the context)
# Every episode kept, the best 25 % by return sampled 4x as often (56 % of the windows).
MIX = ["--config.data.upweight_fraction=0.25", "--config.data.upweight=4"]
# The image encoder trained end to end (the paper's way), 8 windows per step (each takes ~5x as
# long as a frozen 32-window step here), lr 1e-4.
E2E = ["--config.model.frozen_encoder=False", "--config.data.batch_size=8",
       "--config.optim.learning_rate=1e-4", "--config.optim.warmup_steps=50",
       f"--config.train.steps={_env('DT_E2E_STEPS', 800)}"]
E2E_LONG = [f"--config.train.steps={_env('DT_E2E_LONG_STEPS', 1200)}"]
# The drift-on episodes only (75 of the 300; the drift stages' data is a quarter drift-on, the
# paper's "all data" half): in closed loop the DTs above drift in 0.07-0.2 % of their steps
# against the drift coach's 6.4 %, see scripts/drift_calibration.py. Its validation split is
# drawn from the drift-on episodes, so it holds episodes drift_k60_e2e_mix trained on.
DRIFTON = ["--config.data.episode_filter=drift",
           f"--config.train.steps={_env('DT_DRIFTON_STEPS', 600)}"]
SEED_1 = ["--config.seed=1", "--config.data.shuffle_seed=1"]  # initialisation, dropout, order


def train(name: str, config: str, *args: str, workdir: str | None = None) -> dict:
    """A train.py stage writing R/<workdir, default name>."""
    return dict(name=name, run="train", config=config, workdir=f"{R}/{workdir or name}",
                args=list(args))


def dt(name: str, config: str, store: str, *args: str, workdir: str | None = None) -> dict:
    """A Decision Transformer (or BC) on `store`, its encoder ENCODER's."""
    return train(name, config, f"--config.data.store={store}",
                 f"--config.init_encoder_from={ENCODER}", *args, workdir=workdir)


def drift(name: str, init: str, *args: str) -> dict:
    """A DriftModel on all data, from R/<init>'s best."""
    return train(name, "configs/drift.py", f"--config.data.store={PAPER},{NODRIFT}",
                 f"--config.init_from={R}/{init}", *DT, *args)


def collection() -> list[dict]:
    # Episodes collected before the progress cap (env.py) get it now; a no-op otherwise.
    return [
        dict(name="collect_paper", run="collect", config="configs/collect_paper.py"),
        dict(name="collect_nodrift", run="collect", config="configs/collect_nodrift.py"),
        dict(name="repair_rewards_paper", run="collect", config="configs/collect_paper.py",
             args=["--repair_rewards", PAPER]),
        dict(name="repair_rewards_nodrift", run="collect", config="configs/collect_nodrift.py",
             args=["--repair_rewards", NODRIFT]),
    ]


def encoders() -> list[dict]:
    gray = "--config.model.grayscale=True"
    return [
        train("ae", "configs/autoencoder.py", *AE, workdir="ae_rgb"),
        train("ae_gray", "configs/autoencoder.py", *AE, gray),
        # aim-point MSE only, from the autoencoder's encoder ...
        train("planner", "configs/planner.py", *PLANNER, f"--config.init_encoder_from={R}/ae_rgb",
              f"--config.train.steps={PLANNER_STEPS}", "--config.loss.planner_steer_speed=0"),
        # ... then trained on with the coach's steer at 15 m/s in the loss
        train("planner_steer", "configs/planner.py", *PLANNER, f"--config.init_from={R}/planner",
              f"--config.train.steps={PLANNER_STEER_STEPS}",
              "--config.loss.planner_steer_speed=15"),
        # The same two from the grayscale autoencoder: which autoencoder controls better.
        train("planner_gray", "configs/planner.py", *PLANNER, gray,
              f"--config.init_encoder_from={R}/ae_gray", f"--config.train.steps={PLANNER_STEPS}",
              "--config.loss.planner_steer_speed=0"),
        train("planner_steer_gray", "configs/planner.py", *PLANNER, gray,
              f"--config.init_from={R}/planner_gray",
              f"--config.train.steps={PLANNER_STEER_STEPS}",
              "--config.loss.planner_steer_speed=15"),
    ]


def decision_transformers() -> list[dict]:
    return [
        dt("nodrift", "configs/nodrift.py", NODRIFT, *DT),  # steer only, on the no-drift set
        drift("drift", "nodrift"),  # NoDrift's best trained on all data, steer + drift
        # steer + acceleration + drift, the paper's data
        dt("full", "configs/full.py", PAPER, *DT),
        drift("drift_long", "nodrift", *LONG),
        dt("full_long", "configs/full.py", PAPER, *DT, *LONG),
        drift("drift_xl", "nodrift", *XL),
        drift("drift_k60", "nodrift", *K60, *LONG),
        drift("drift_k60_xl", "nodrift", *K60, *XL),
        # drift_k60 again with another seed: how far apart two runs of one recipe land
        drift("drift_k60_s1", "nodrift", *K60, *LONG, *SEED_1),
        # returns-to-go divided by 10, not 100: two laps 10 steps apart differ by ~10 in return,
        # 0.1 input units at scale 100, 1.0 at scale 10
        drift("drift_k60_rtg10", "nodrift", *K60, *LONG, "--config.model.rtg_scale=10"),
        # Only the best 10 % of the training episodes by return (24 episodes, all with drift,
        # median 603 steps, every one faster than the noiseless coaches; the validation split is
        # unchanged). Evaluated at its last checkpoint (@latest): the validation split keeps the
        # no-drift episodes, so its drift loss rises as the run learns the top episodes'
        # drifting, and "best" would pick a barely trained step.
        drift("drift_k60_top10", "nodrift", *K60, *LONG, "--config.data.top_fraction=0.1"),
        drift("drift_k60_mix", "nodrift", *K60, *LONG, *MIX),
        # drift_k60's best with its encoder trained end to end; then the same on the data mix
        drift("drift_k60_e2e", "drift_k60", *K60, *E2E),
        drift("drift_k60_e2e_mix", "drift_k60", *K60, *E2E, *MIX),
        # drift_k60_e2e_mix's best trained on (its validation loss was still falling at step
        # 800) with a stronger mix: the best 10 % sampled 8x, about half the windows
        drift("drift_k60_e2e_mix10", "drift_k60_e2e_mix", *K60, *E2E, *E2E_LONG,
              "--config.data.upweight_fraction=0.1", "--config.data.upweight=8"),
        drift("drift_k60_e2e_drifton", "drift_k60_e2e_mix", *K60, *E2E, *DRIFTON),
        drift("drift_k60_e2e_drifton_s1", "drift_k60_e2e_mix", *K60, *E2E, *DRIFTON, *SEED_1),
        # The past drift flags kept out of the action tokens: the DTs above copy their last
        # drift flag (a drift run of the coach is many steps long), so in closed loop they never
        # start drifting, and with a lower threshold never stop.
        drift("drift_k60_e2e_nodriftin", "drift_k60_e2e_mix", *K60, *E2E, *MIX,
              "--config.model.hidden_action_inputs=('drift',)"),
        # drift_k60's best trained on, at a third of the learning rate
        drift("drift_k60_ft", "drift_k60", *K60, "--config.optim.learning_rate=1e-4",
              "--config.optim.warmup_steps=50",
              f"--config.train.steps={_env('DT_FT_STEPS', 1500)}"),
        # the FullModel's network without return conditioning; then on the best 25 % by return
        dt("bc", "configs/bc.py", PAPER, *DT),
        dt("bc_top", "configs/bc.py", PAPER, "--config.data.top_fraction=0.25", *DT,
           workdir="bc_top25"),
    ]


def dt_row(name: str, run: str, target: int | None = 285, extra: str = "") -> str:
    """An evaluate.py controller: the DT of R/<run> (`run@latest`: its last checkpoint)."""
    return f"{name}=dt:{R}/{run}" + (f"#target={target}" if target else "") + extra


CONTROLLERS = [
    "coach", "coach_drift", "ai", f"planner=planner:{R}/planner",
    f"planner_steer=planner:{R}/planner_steer", dt_row("NoDriftModel", "nodrift", None),
    dt_row("DriftModel", "drift", None), dt_row("FullModel", "full", None),
    dt_row("BC", "bc", None), dt_row("BC_top25", "bc_top25", None),
    f"planner_gray=planner:{R}/planner_gray",
    f"planner_steer_gray=planner:{R}/planner_steer_gray",
    dt_row("DriftModel_long", "drift_long", None), dt_row("FullModel_long", "full_long", None),
    dt_row("DriftModel_long_t285", "drift_long"),
    dt_row("DriftModel_long_t350", "drift_long", 350),
    dt_row("FullModel_long_t285", "full_long"), dt_row("DriftModel_long_t275", "drift_long", 275),
    dt_row("DriftModel_xl", "drift_xl"), dt_row("DriftModel_xl_t275", "drift_xl", 275),
    dt_row("DriftModel_k60", "drift_k60"), dt_row("DriftModel_k60_ft", "drift_k60_ft"),
    dt_row("DriftModel_k60_t280", "drift_k60", 280),
    dt_row("DriftModel_k60_t290", "drift_k60", 290),
    dt_row("DriftModel_k60_t300", "drift_k60", 300),
    dt_row("DriftModel_k60_xl", "drift_k60_xl"), dt_row("DriftModel_k60_s1", "drift_k60_s1"),
    dt_row("DriftModel_k60_rtg10", "drift_k60_rtg10"),
    dt_row("DriftModel_k60_top10", "drift_k60_top10@latest"),
    dt_row("DriftModel_k60_mix", "drift_k60_mix@latest"),
    dt_row("DriftModel_k60_e2e", "drift_k60_e2e"),
    dt_row("DriftModel_k60_e2e_mix", "drift_k60_e2e_mix"),
    dt_row("DriftModel_k60_e2e_mix_dt-1", "drift_k60_e2e_mix", extra="#drift_threshold=-1"),
    dt_row("DriftModel_k60_e2e_mix10", "drift_k60_e2e_mix10"),
    dt_row("DriftModel_k60_e2e_drifton", "drift_k60_e2e_drifton"),
    dt_row("DriftModel_k60_e2e_drifton_s1", "drift_k60_e2e_drifton_s1"),
    dt_row("DriftModel_k60_e2e_nodriftin", "drift_k60_e2e_nodriftin"),
]


def evaluation() -> dict:
    return dict(name="eval", run="evaluate",
                args=["--runs", EVAL_RUNS, "--out", f"{R}/eval", "--video", "--controllers",
                      ",".join(CONTROLLERS)])


def stages():
    return collection() + encoders() + decision_transformers() + [evaluation()]
