"""Stage: a closed-loop round's episodes: a learner drives, mixed with the coach by DAgger's
beta, and the coach labels every step (its action, and the exact aim point).

    python collect.py --config configs/lighthouse/dagger_collect.py:planner1

"plannerN": round N of the image planner: the planner of round N-1 drives with probability
1 - beta_N, beta_N = 0.5 ** N (DAgger's geometric schedule after beta_1 = 1, the coach's own
data of round 0), from a random start perturbation of up to 15 steps.
"dtN": round N of the DriftModel (the Online DT's way): round N-1's DT drives alone
(beta 0) at several target returns around and above the evaluation's 285 (exploration by the
return asked for, and by the start perturbation); the coach still labels every step.
"dtxN": round N of the exploring lane (the Online DT's stochastic rollouts): the model of round
N-1 of that lane (round 0: the offline DriftModel; then drift_x{N-1}_steer) drives alone at targets up to above the best
return in the data, with correlated steering noise (actors.ExplorationActor, max sigma
EXPLORE_NOISE) and a start perturbation; twice as many episodes as "dtN".
"dtsN": round N of the soft-steering lane: the model of round N-1 of that lane (round 0: the
exploring lane's last, drift_x3_steer) drives alone at the same targets, its steer scaled by a
factor drawn per episode from U(STEER_SCALE_MIN, 1) (actors.ExplorationActor): whole laps of
softer steering, each with its true return.
"ndxN": round N of the no-drift exploring lane: the NoDriftModel of round N-1 of that lane
(dt.nodrift_workdir) drives alone at the exploring targets with the same correlated steering
noise, the no-drift coach labelling every step. "ndbN": the same for its behaviour-cloning
control (dt.nodrift_workdir(n, bc=True)).
"dthN": round N of the drift-hold lane (the Online DT's stochastic rollouts): the DriftModel of
round N-1 of that lane (round 0: dt.py:drift_hold) drives alone at targets up to the best
return of the drift-hold data, its drift drawn with its predicted probability (drift_sample),
from a start perturbation; its episodes keep their true returns.
"dtmN" (and "dtmN_sS", training seed S; "ftmN[_sS]": the FullModel's): round N of the
drift-macro lane: the DriftModel of round N-1 of that lane and seed (round 0:
dt.py:drift_macro) drives alone with its drift macro (dt.MACRO: each drift it starts held, then
a cooldown) at targets up to the best return of the drift-hold data, from a start
perturbation; its episodes keep their true returns.
"e2mN[_sS]" / "e2xN[_sS]": round N of the end-to-end lane (configs/lighthouse/e2e_rounds.py):
that lane's DriftModel of round N-1 and training seed S (round 0: e2e_macro_shipped.py's)
drives alone with the drift macro at E2E_TARGETS (its screen's target and above), from a start
perturbation; "e2x" with correlated steering noise (max sigma EXPLORE_NOISE), "e2m" without;
"f2mN[_sS]" / "f2xN[_sS]" the same for that lane's FullModel, "b2mN[_sS]" / "b2xN[_sS]" for its
behaviour-cloning control; "d2mN[_sS]" / "d2xN[_sS]" (N >= 2) for the DriftModel whose drift
decision is labelled by the coach too (e2e_rounds.py's expert_drift variant, its round N-1);
"t2mN[_sS]" / "t2xN[_sS]" (N >= 2) for its fast-laps model of round N-1 (drift_e2e_rN_top);
"tcmN[_sS]" / "tcxN[_sS]" for configs/lighthouse/e2e_top.py's model of round N-1 (drift_top_cN),
and "tcsN[_sS]" ("fcsN[_sS]", "bcsN[_sS]") for the same model with its near-even drift decisions drawn (drift_sample with
drift_band SAMPLE_BAND: a logit within it of 0 drifts with its probability, the rest as they are),
"fcmN[_sS]" / "fcxN[_sS]" for its FullModel (full_top_cN), "bcmN[_sS]" / "bcxN[_sS]" for its
behaviour-cloning control (bc_top_cN), "famN[_sS]" / "faxN[_sS]" / "fasN[_sS]" for its FullModel
with the acceleration a decision (fulla_top_cN), "bamN[_sS]" / "baxN[_sS]" / "basN[_sS]" for its
behaviour-cloning control so (bca_top_cN); "n2mN[_sS]" / "n2xN[_sS]" for
configs/lighthouse/nodrift_top.py's NoDriftModel of round N-1 (round 0: nodrift_e2e_shipped) and
"ncmN[_sS]" / "ncxN[_sS]" for its top round N-1, the no-drift coach labelling (no macro);
"fatN[_sS]" a second batch of "fasN[_sS]"'s drawn decisions (e2e_top.py's s60 variant);
"dfm4[_sS]" / "dfx4[_sS]" laps of the DriftModel's final model (e2e_top.py's dd variant:
DriftModel_final_sS, drift_top_c3_ss[_sS], drives; "dfx" with steering noise).
Race seeds are ones no evaluation uses (30_000 / 40_000 / 50_000 / 60_000 / 90_000 / 95_000
/ 110_000 / 120_000 (ftm: 150_000; e2m: 200_000; e2x: 300_000; f2m: 400_000; f2x: 500_000;
b2m: 600_000; b2x: 700_000; d2m: 800_000; d2x: 900_000; t2m: 1_000_000; t2x: 1_100_000;
tcm: 1_200_000; tcx: 1_300_000; fcm: 1_400_000; fcx: 1_500_000; bcm: 1_600_000;
bcx: 1_700_000; tcs: 1_800_000; fcs: 1_900_000; bcs: 2_000_000; fam: 2_100_000;
fax: 2_200_000; fas: 2_300_000; bam: 2_400_000; bax: 2_500_000; bas: 2_600_000; n2m: 2_700_000; n2x: 2_800_000;
ncm: 2_900_000; ncx: 3_000_000; fat: 3_100_000;
dfm: 3_200_000; dfx: 3_300_000)
+ 10_000 S + 1000 N + i;
evaluations: 1234 + r).
"""

from configs import collect_small
from configs.lighthouse import dt, paths, planner

EPISODES = 30
DT_TARGETS = (270.0, 285.0, 300.0, 315.0)
EXPLORE_EPISODES = 60
EXPLORE_TARGETS = (285.0, 300.0, 315.0)
EXPLORE_NOISE = 0.4
STEER_SCALE_MIN = 0.4
HOLD_TARGETS = (320.0, 340.0, 360.0)  # the drift-hold data's best return: 359.9
E2E_TARGETS = (300.0, 320.0, 340.0)  # the end-to-end DTs' pick (300) and above
E2E_EPISODES = 30
SAMPLE_BAND = 3.0  # tcs: only drift decisions with a logit in (-3, 3) are drawn


def get_config(arg="planner1"):
    config = collect_small.get_config()
    config.max_steps = 1000  # a learner that gets stuck: cut, but its way back is kept
    if arg.startswith("planner"):
        n = int(arg[len("planner"):])
        config.store = f"{paths.DAGGER_DATA}/planner_r{n}"
        config.base_seed = 30_000 + 1000 * n
        config.schedule = [dict(controller="learner",
                                learner=f"planner:{planner.workdir(n - 1)}", beta=0.5 ** n,
                                drift=True, perturb_max_steps=15, round=n, episodes=EPISODES)]
        return config
    lanes = {  # prefix: (store, seed base, the learner of round n - 1, targets, episodes, extra)
        "dt": ("dt_r", 40_000, dt.workdir, DT_TARGETS, EPISODES, {}),
        "ndx": ("ndx_r", 90_000, dt.nodrift_workdir, EXPLORE_TARGETS, EXPLORE_EPISODES,
                dict(steer_noise=EXPLORE_NOISE, drift=False)),
        "ndb": ("ndb_r", 95_000, lambda r: dt.nodrift_workdir(r, bc=True), EXPLORE_TARGETS,
                EXPLORE_EPISODES, dict(steer_noise=EXPLORE_NOISE, drift=False)),
        "dth": ("dth_r", 110_000, dt.hold_workdir, HOLD_TARGETS, EXPLORE_EPISODES,
                dict(drift_sample=True)),
        "dtx": ("dtx_r", 50_000, dt.explore_workdir, EXPLORE_TARGETS, EXPLORE_EPISODES,
                dict(steer_noise=EXPLORE_NOISE)),
        "dts": ("dts_r", 60_000, dt.soft_workdir, EXPLORE_TARGETS, EXPLORE_EPISODES,
                dict(steer_scale_min=STEER_SCALE_MIN)),
    }
    seeded_lanes = _seeded_macro_lanes()
    if arg[:3] in seeded_lanes:
        return _seeded_macro_round(config, arg, seeded_lanes[arg[:3]])
    prefix = arg.rstrip("0123456789")
    if prefix in lanes and arg[len(prefix):]:
        n = int(arg[len(prefix):])
        store, seeds, learner, targets, episodes, extra = lanes[prefix]
        config.store = f"{paths.DAGGER_DATA}/{store}{n}"
        config.base_seed = seeds + 1000 * n
        config.schedule = [{**dict(controller="learner", learner=f"dt:{learner(n - 1)}",
                                   beta=0.0, drift=True, target_returns=list(targets),
                                   perturb_max_steps=15, round=n, episodes=episodes), **extra}]
        return config
    raise ValueError(f"unknown closed-loop collection {arg!r}: plannerN, dtN, dtxN, dtsN, "
                     "ndxN, ndbN, dthN or "
                     + ", ".join(f"{prefix}N[_sS]" for prefix in seeded_lanes))


def _seeded_macro_lanes() -> dict:
    """prefix: (seed base, the learner of round n - 1 of seed s, targets, episodes, extra)."""
    from configs.lighthouse import e2e_rounds, e2e_top, nodrift_top  # they import this module

    no_drift = dict(drift=False, hold_steps=0, cooldown_steps=0)  # the no-drift coach labels

    return {
        "dtm": (120_000, lambda n, s: dt.macro_workdir(n, s, "drift"), HOLD_TARGETS,
                EXPLORE_EPISODES, {}),
        "ftm": (150_000, lambda n, s: dt.macro_workdir(n, s, "full"), HOLD_TARGETS,
                EXPLORE_EPISODES, {}),
        "e2m": (200_000, e2e_rounds.learner, E2E_TARGETS, E2E_EPISODES, {}),
        "e2x": (300_000, e2e_rounds.learner, E2E_TARGETS, E2E_EPISODES,
                dict(steer_noise=EXPLORE_NOISE)),
        "f2m": (400_000, lambda n, s: e2e_rounds.learner(n, s, "full"), E2E_TARGETS,
                E2E_EPISODES, {}),
        "f2x": (500_000, lambda n, s: e2e_rounds.learner(n, s, "full"), E2E_TARGETS,
                E2E_EPISODES, dict(steer_noise=EXPLORE_NOISE)),
        "b2m": (600_000, lambda n, s: e2e_rounds.learner(n, s, "bc"), E2E_TARGETS,
                E2E_EPISODES, {}),
        "b2x": (700_000, lambda n, s: e2e_rounds.learner(n, s, "bc"), E2E_TARGETS,
                E2E_EPISODES, dict(steer_noise=EXPLORE_NOISE)),
        "d2m": (800_000, e2e_rounds.drift_label_learner, E2E_TARGETS, E2E_EPISODES, {}),
        "d2x": (900_000, e2e_rounds.drift_label_learner, E2E_TARGETS, E2E_EPISODES,
                dict(steer_noise=EXPLORE_NOISE)),
        "t2m": (1_000_000, lambda n, s: e2e_rounds.top_workdir(s, n), E2E_TARGETS,
                E2E_EPISODES, {}),
        "t2x": (1_100_000, lambda n, s: e2e_rounds.top_workdir(s, n), E2E_TARGETS,
                E2E_EPISODES, dict(steer_noise=EXPLORE_NOISE)),
        "tcm": (1_200_000, e2e_top.workdir, E2E_TARGETS, E2E_EPISODES, {}),
        "tcx": (1_300_000, e2e_top.workdir, E2E_TARGETS, E2E_EPISODES,
                dict(steer_noise=EXPLORE_NOISE)),
        **{lanes[noise]: (base + 100_000 * noise, lambda n, s, f=family: e2e_top.workdir(n, s, f),
                          E2E_TARGETS, E2E_EPISODES, dict(steer_noise=EXPLORE_NOISE) if noise else {})
           for family, base in (("full", 1_400_000), ("bc", 1_600_000), ("fulla", 2_100_000),
                                ("bca", 2_400_000))
           for lanes in [e2e_top.FAMILY_LANES[family]] for noise in (0, 1)},
        **{e2e_top.SAMPLE_LANES[family]: (base, lambda n, s, f=family: e2e_top.workdir(n, s, f),
                                          E2E_TARGETS, E2E_EPISODES,
                                          dict(drift_sample=True, drift_band=SAMPLE_BAND))
           for family, base in (("drift", 1_800_000), ("full", 1_900_000), ("bc", 2_000_000),
                                ("fulla", 2_300_000), ("bca", 2_600_000))},
        **{e2e_top.MORE_SAMPLE_LANES[family]: (base, lambda n, s, f=family: e2e_top.workdir(n, s, f),
                                               E2E_TARGETS, E2E_EPISODES,
                                               dict(drift_sample=True, drift_band=SAMPLE_BAND))
           for family, base in (("fulla", 3_100_000),)},
        # the DriftModel's final model of seed S drives (e2e_top.py's dd variant): "dfm4", "dfx4"
        **{lane: (base, lambda n, s: e2e_top.final_driver(n, s), E2E_TARGETS, E2E_EPISODES,
                  dict(steer_noise=EXPLORE_NOISE) if noise else {})
           for (lane, base), noise in zip(e2e_top.FINAL_DRIVER_LANES.items(), (0, 1),
                                          strict=True)},
        **{lanes[noise]: (base + 100_000 * noise, learner, nodrift_top.TARGETS, E2E_EPISODES,
                          {**no_drift, **(dict(steer_noise=EXPLORE_NOISE) if noise else {})})
           for lanes, base, learner in ((nodrift_top.ROUND1_LANES, 2_700_000,
                                         nodrift_top.e2e_workdir),
                                        (nodrift_top.TOP_LANES, 2_900_000, nodrift_top.workdir))
           for noise in (0, 1)},
    }


def _seeded_macro_round(config, arg: str, lane: tuple):
    """Round N of training seed S of a lane whose learner drives alone with the drift macro:
    "<prefix>N[_sS]", its own store and race seeds."""
    name, seed = dt.seeded(arg)
    n = int(name[3:]) if name[3:].isdigit() else 0
    if n < 1:
        raise ValueError(f"unknown closed-loop collection {arg!r}: {arg[:3]}N[_sS], N >= 1")
    base, learner, targets, episodes, extra = lane
    suffix = f"_s{seed}" if seed else ""
    config.store = f"{paths.DAGGER_DATA}/{arg[:3]}_r{n}{suffix}"
    config.base_seed = base + 10_000 * seed + 1000 * n
    hold, cooldown = dt.MACRO
    config.schedule = [{**dict(controller="learner", learner=f"dt:{learner(n - 1, seed)}",
                               beta=0.0, drift=True, target_returns=list(targets),
                               perturb_max_steps=15, round=n, hold_steps=hold,
                               cooldown_steps=cooldown, episodes=episodes), **extra}]
    return config
