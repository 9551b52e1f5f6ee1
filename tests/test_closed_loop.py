"""The actor interface, the one episode loop, and closed-loop collection (DAgger's mixture)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import ml_collections
import numpy as np
import pytest
from conftest import write_collect_config

from jaxkart import actors, collect, episode_store, rollout

ROOT = Path(__file__).parent.parent


class FakeEnv:
    """A stand-in for SuperTuxKartEnv: the kart can move from step 3, the episode lasts
    `length` steps, the reward is the executed steer (so the record shows what was executed)."""

    render_images = False

    def __init__(self, length=12):
        self.length = length

    def _obs(self):
        return {"image": np.zeros((2, 2, 3), np.uint8),
                "velocity": np.array([self.t, 0, 0], np.float32),
                "rotation": np.zeros(4, np.float32)}

    def _info(self):
        return {"aim": np.array([0.1 * self.t, 0.0], np.float32), "steps": self.t,
                "can_move": self.t >= 3, "return": self.ret, "finished": self.t >= self.length,
                "rescues": 0, "distance": float(self.t), "finish_time": None}

    def reset(self, seed=None):
        self.t, self.ret = 0, 0.0
        return self._obs(), self._info()

    def step(self, action):
        self.t += 1
        reward = float(action["steer"])
        self.ret += reward
        return self._obs(), reward, self.t >= self.length, False, self._info()


class Constant(actors.Actor):
    def __init__(self, steer, name):
        self.steer, self.name, self.seen = steer, name, []

    def act(self, obs, info):
        return {"steer": self.steer, "acceleration": 1.0, "drift": 0, "brake": 0}

    def observe(self, executed, reward):
        self.seen.append((executed["steer"], reward))


def test_mixture_follows_beta_and_labels_every_step_with_the_expert():
    shares = {}
    for beta in (0.0, 0.5, 1.0):
        expert, learner = Constant(1.0, "expert"), Constant(-1.0, "learner")
        mixture = actors.MixtureActor(expert, learner, beta)
        result = rollout.run_episode(FakeEnv(400), mixture, seed=5, record=True)
        arrays = result.arrays
        acted = arrays["expert_acted"].astype(bool)
        shares[beta] = acted.mean()
        # The executed action is the expert's exactly where the expert acted.
        np.testing.assert_array_equal(arrays["actions"][:, 0], np.where(acted, 1.0, -1.0))
        # The label is the expert's action on every step, whoever drove.
        np.testing.assert_array_equal(arrays["expert_actions"][:, 0], np.ones(400))
        # Both actors were told what was executed.
        assert [s for s, _ in learner.seen] == list(arrays["actions"][:, 0])
        assert [s for s, _ in expert.seen] == list(arrays["actions"][:, 0])
    assert shares[0.0] == 0.0 and shares[1.0] == 1.0 and 0.4 < shares[0.5] < 0.6
    # The draws come from the episode's seed: the same seed, the same episode.
    again = rollout.run_episode(FakeEnv(400), actors.MixtureActor(
        Constant(1.0, "e"), Constant(-1.0, "l"), 0.5), seed=5, record=True)
    np.testing.assert_array_equal(again.arrays["expert_acted"], arrays_of(0.5, seed=5))
    other = arrays_of(0.5, seed=6)
    assert (other != again.arrays["expert_acted"]).any()


def arrays_of(beta, seed):
    mixture = actors.MixtureActor(Constant(1.0, "e"), Constant(-1.0, "l"), beta)
    return rollout.run_episode(FakeEnv(400), mixture, seed=seed, record=True
                               ).arrays["expert_acted"]


def test_bad_beta_is_refused():
    with pytest.raises(ValueError, match="beta"):
        actors.MixtureActor(Constant(1, "e"), Constant(0, "l"), 1.5)


def test_exploration_noise_is_correlated_seeded_and_seen_by_the_actor():
    steers = {}
    for seed in (3, 3, 4):
        actor = Constant(0.0, "l")
        explorer = actors.ExplorationActor(actor, max_sigma=0.5, theta=0.1)
        result = rollout.run_episode(FakeEnv(600), explorer, seed=seed, record=True)
        executed = result.arrays["actions"][:, 0]
        # The wrapped actor is told the noisy action that was executed.
        assert [s for s, _ in actor.seen] == list(executed)
        assert 0.0 < explorer.sigma <= 0.5 and explorer.describe()["steer_noise"] == explorer.sigma
        assert np.all(np.abs(executed) <= 1.0)
        # Correlated (an OU process with a 10-step correlation time), not white noise.
        assert np.corrcoef(executed[:-1], executed[1:])[0, 1] > 0.7
        assert 0.3 * explorer.sigma < executed.std() < 2.0 * explorer.sigma
        steers.setdefault(seed, []).append(executed)
    np.testing.assert_array_equal(*steers[3])  # the seed fixes the episode
    assert (steers[4][0] != steers[3][0]).any()
    # No noise: the actor's own actions.
    plain = rollout.run_episode(FakeEnv(50), actors.ExplorationActor(Constant(0.25, "l"), 0.0),
                                seed=3, record=True)
    assert list(plain.arrays["actions"][:, 0]) == [0.25] * 50
    with pytest.raises(ValueError, match="max_sigma"):
        actors.ExplorationActor(Constant(0, "l"), -0.1)
    # A steer scale per episode: the actor's steer times U(min_scale, 1), fixed by the seed,
    # and the noise of a seed the same with or without it.
    scaled = {}
    for seed in (3, 3, 4, 5):
        explorer = actors.ExplorationActor(Constant(0.5, "l"), 0.0, min_scale=0.4)
        result = rollout.run_episode(FakeEnv(20), explorer, seed=seed, record=True)
        assert 0.4 <= explorer.scale < 1.0 and explorer.describe()["steer_scale"] == explorer.scale
        np.testing.assert_allclose(result.arrays["actions"][:, 0], 0.5 * explorer.scale)
        scaled.setdefault(seed, []).append(explorer.scale)
    assert scaled[3][0] == scaled[3][1] and len({scaled[3][0], scaled[4][0], scaled[5][0]}) == 3
    noisy = actors.ExplorationActor(Constant(0.0, "l"), 0.5, min_scale=0.4)
    noisy_steer = rollout.run_episode(FakeEnv(600), noisy, seed=3, record=True).arrays["actions"]
    np.testing.assert_array_equal(noisy_steer[:, 0], steers[3][0])
    with pytest.raises(ValueError, match="min_scale"):
        actors.ExplorationActor(Constant(0, "l"), 0.1, min_scale=0.0)


def test_episode_loop_aligns_steps_and_applies_the_perturbation():
    actor = Constant(0.25, "a")
    result = rollout.run_episode(FakeEnv(12), actor, seed=0, record=True,
                                 steer_perturbation=np.array([-0.5, 0.5]))
    arrays, record = result.arrays, result.record
    # The kart can move after step 3, so steps 3 and 4 (0-based) are perturbed.
    assert list(arrays["actions"][:, 0]) == [0.25] * 3 + [-0.5, 0.5] + [0.25] * 7
    assert record["perturb_steps"] == 2 and record["perturb_start"] == 3
    # Step t holds o_t (velocity x = t) and the aim point at o_t, then a_t and r_t.
    np.testing.assert_array_equal(arrays["velocity"][:, 0], np.arange(12))
    np.testing.assert_allclose(arrays["aim_points"][:, 0], 0.1 * np.arange(12), rtol=1e-6)
    np.testing.assert_array_equal(arrays["rewards"], arrays["actions"][:, 0])
    assert [s for s, _ in actor.seen] == list(arrays["actions"][:, 0])
    assert record["steps"] == 12 and record["finished"] and record["drift_steps"] == 0
    assert record["actor_s"] >= 0 and record["env_s"] >= 0


class AlwaysDrift:
    """A stand-in for jaxkart.policy.Policy that wants to drift every step; it records the
    actions its context was told were executed (override_action)."""

    def __init__(self):
        self.overridden, self.t = [], 0

    def reset(self, target_return=None, seed=None):
        self.overridden, self.t = [], 0

    def act(self, obs):
        self.t += 1
        return {"steer": 0.5, "acceleration": 1.0, "drift": 1, "brake": 0}

    def override_action(self, action):
        self.overridden.append((self.t - 1, action["drift"]))

    def observe(self, reward):
        pass


def test_a_dts_drift_macro_holds_then_cools_down_and_its_context_sees_it():
    policy = AlwaysDrift()
    actor = actors.PolicyActor(policy, {"workdir": "w"}, hold=(3, 2))
    arrays = rollout.run_episode(FakeEnv(16), actor, seed=0, record=True,
                                 steer_perturbation=np.array([0.0])).arrays
    drifts = list(arrays["actions"][:, 2].astype(int))
    # Step 3 is the perturbation (no drift executed): the hold starts afresh at step 4.
    assert drifts == [1, 1, 1, 0, 1, 1, 1, 0, 0, 1, 1, 1, 0, 0, 1, 1]
    # The DT's context is told each step whose executed drift was not its own (it wanted 1).
    assert [t for t, d in policy.overridden] == [i for i, d in enumerate(drifts) if d == 0]
    assert actor.describe()["hold_steps"] == 3 and actor.describe()["drift_holds"] == 4
    actor.reset(seed=1)  # a new episode: the macro starts over
    assert actor.act({}, {})["drift"] == 1 and actor.describe()["drift_holds"] == 1
    with pytest.raises(ValueError, match="hold_steps >= 1"):
        actors.PolicyActor(policy, hold=(0, 2))
    assert "acceleration_threshold" not in actor.describe()  # no model config: none
    policy.model_config = ml_collections.ConfigDict({"acceleration_threshold": 0.5})
    # a rollout's meta says its throttle was a decision
    assert actors.PolicyActor(policy).describe()["acceleration_threshold"] == 0.5


class RenderedFakeEnv(FakeEnv):
    """FakeEnv with frames: frame t is all t, except that `glitch` (a step) draws one pixel
    differently, as a renderer's race would."""

    render_images = True
    glitch = None

    def _obs(self):
        image = np.full((2, 2, 3), self.t % 256, np.uint8)
        if self.t == self.glitch:
            image[0, 0, 0] ^= 1
        return dict(super()._obs(), image=image)


def test_episode_digests_find_one_changed_pixel_and_where_two_plays_part(monkeypatch):
    from jaxkart.evaluation.compare import comparable, parting_step

    def play(env, steer=0.25):
        return rollout.run_episode(env, Constant(steer, "a"), seed=0).record

    first, again = play(RenderedFakeEnv(120)), play(RenderedFakeEnv(120))
    assert comparable(first) == comparable(again) and first["digests"]["frames"]
    # a mark every 50 steps and one at the end
    assert first["digests"]["every"] == 50
    assert all(len(first["digests"][f"{k}_at"]) == 3 for k in ("frames", "state", "actions"))
    glitched = RenderedFakeEnv(120)
    glitched.glitch = 77
    other = play(glitched)
    # one bit of one frame: the same lap in every other field, and the frames part by step 100
    assert other["digests"]["frames"] != first["digests"]["frames"]
    assert {k: other["digests"][k] for k in ("state", "actions", "state_at", "actions_at")} == {
        k: first["digests"][k] for k in ("state", "actions", "state_at", "actions_at")}
    assert other["steps"] == first["steps"] and comparable(other) != comparable(first)
    assert parting_step(first, other) == 100 and parting_step(first, other, "state") is None
    # marked every step, the exact step: frame 77; a different action parts from step 1 (the
    # action of step 0), and the state it leads to (the reward) at the same step
    monkeypatch.setenv("JAXKART_DIGEST_EVERY", "1")
    fine, fine_glitched = play(RenderedFakeEnv(120)), play(glitched)
    assert len(fine["digests"]["frames_at"]) == 120
    assert parting_step(fine, fine_glitched) == 77
    steered = play(RenderedFakeEnv(120), steer=0.5)
    assert parting_step(fine, steered, "actions") == 1 == parting_step(fine, steered, "state")
    assert parting_step(fine, steered, "frames") is None
    # marks at different intervals: the whole digests are compared, not the marks
    assert comparable(fine, first) == comparable(first, fine)
    assert parting_step(fine, first) is None
    unrendered = play(FakeEnv(120))
    assert unrendered["digests"]["frames"] is None and unrendered["digests"]["frames_at"] is None
    assert unrendered["digests"]["actions"] == fine["digests"]["actions"]
    # records written before the digests existed compare on their other fields
    old = {k: v for k, v in first.items() if k != "digests"}
    assert comparable(first, old) == comparable(old, first)
    monkeypatch.setenv("JAXKART_DIGEST_EVERY", "0")
    with pytest.raises(ValueError, match="at least 1"):
        play(FakeEnv(3))


def test_schedule_learner_groups_and_their_record():
    class Config:
        base_seed = 100
        schedule = [dict(controller="coach", drift=True, noise_level=0.0, episodes=1),
                    dict(controller="learner", learner="dt:runs/x", beta=0.25,
                         target_returns=[280, 300], perturb_max_steps=15, round=2,
                         steer_noise=0.3, episodes=3)]

    specs = collect.expand_schedule(Config)
    assert [s.controller for s in specs] == ["coach", "learner", "learner", "learner"]
    assert [s.target_return for s in specs[1:]] == [280.0, 300.0, 280.0]
    assert specs[1].beta == 0.25 and specs[1].round == 2 and specs[1].perturb_max_steps == 15
    assert specs[1].steer_noise == 0.3 and specs[0].steer_noise == 0.0
    assert specs[1].steer_scale_min == 1.0 and "steer_scale_min" not in collect.spec_record(
        specs[1])  # at its default: left out of the record, as older stores were written
    # A coach episode's record has no closed-loop fields (older stores still match).
    assert set(collect.spec_record(specs[0])) == {"index", "controller", "drift", "noise_level",
                                                  "seed"}
    assert collect.spec_record(specs[1])["learner"] == "dt:runs/x"
    Config.schedule = [dict(controller="learner", learner="dt:runs/x", target_returns=[300],
                            hold_steps=16, cooldown_steps=6, episodes=1)]
    held = collect.spec_record(collect.expand_schedule(Config)[0])
    assert (held["hold_steps"], held["cooldown_steps"]) == (16, 6)
    for bad, match in ((dict(controller="learner", learner="nope", episodes=1), "learner="),
                       (dict(controller="learner", learner="dt:runs/x", episodes=1),
                        "target_returns"),
                       (dict(controller="learner", learner="planner:x", beta=2, episodes=1),
                        "beta"),
                       (dict(controller="learner", learner="planner:x", steer_noise=-1,
                             episodes=1), "steer_noise"),
                       (dict(controller="learner", learner="planner:x", steer_scale_min=0,
                             episodes=1), "steer_scale_min"),
                       (dict(controller="learner", learner="planner:x", drift_sample=True,
                             episodes=1), "drift_sample"),
                       (dict(controller="learner", learner="planner:x", hold_steps=10,
                             episodes=1), "hold_steps"),
                       (dict(controller="learner", learner="dt:x", target_returns=[1],
                             drift_band=2.0, episodes=1), "drift_band"),
                       (dict(controller="learner", learner="dt:x", target_returns=[1],
                             cooldown_steps=3, episodes=1), "cooldown needs"),
                       (dict(controller="learner", learner="dt:x", target_returns=[1],
                             hold_steps=-2, episodes=1), "must be >= 0")):
        Config.schedule = [bad]
        with pytest.raises(ValueError, match=match):
            collect.expand_schedule(Config)


def test_schedule_drift_hold_reaches_the_coach_and_its_record():
    class Config:
        base_seed = 0
        schedule = [dict(controller="coach", drift=True, noise_level=0.5, drift_hold=30,
                         episodes=2)]

    specs = collect.expand_schedule(Config)
    assert [s.drift_hold for s in specs] == [30, 30]
    assert collect.spec_record(specs[0])["drift_hold"] == 30
    actor = collect.make_actor(specs[0], difficulty=0)
    assert actor.coach.drift_hold == 30 and actor.coach.noise_level == 0.5
    meta = {"index": 0, "seed": 0, "controller": "coach", "drift": True, "noise_level": 0.5,
            "drift_hold": 20}
    assert "drift_hold=20" in collect._episode_mismatch(meta, specs[0], {})
    assert "drift_hold_min" not in collect.spec_record(specs[0])  # at its default: older stores
    # The shortest hold drawn: every episode's hold in [10, 24], and its record says so.
    Config.schedule = [dict(controller="coach", drift=True, noise_level=0.0, drift_hold=24,
                            drift_hold_min=10, episodes=30)]
    focused = collect.expand_schedule(Config)
    assert collect.spec_record(focused[0])["drift_hold_min"] == 10
    holds = []
    for spec in focused:
        coach = collect.make_actor(spec, difficulty=0).coach
        coach.reset(spec.seed)
        holds.append(coach.hold_steps)
        assert coach.describe()["drift_hold_min"] == 10
    assert min(holds) >= 10 and max(holds) <= 24 and len(set(holds)) > 5
    Config.schedule = [dict(controller="coach", drift=True, drift_hold=16, drift_hold_min=16,
                            drift_cooldown=6, episodes=1)]
    [macro] = collect.expand_schedule(Config)
    assert collect.spec_record(macro)["drift_cooldown"] == 6
    assert "drift_cooldown" not in collect.spec_record(focused[0])  # drawn: the default
    coach = collect.make_actor(macro, difficulty=0).coach
    coach.reset(macro.seed)
    assert (coach.hold_steps, coach.cooldown_steps) == (16, 6)
    assert "drift_hold_min=1" in collect._episode_mismatch(
        dict(meta, drift_hold=24, noise_level=0.0, drift_hold_min=1), focused[0], {})
    for bad in (dict(controller="coach", drift=False, drift_hold=10, episodes=1),
                dict(controller="learner", learner="planner:x", drift_hold=10, episodes=1),
                dict(controller="coach", drift=True, drift_hold=-2, episodes=1),
                dict(controller="coach", drift=True, drift_hold=10, drift_hold_min=11,
                     episodes=1),
                dict(controller="coach", drift=True, drift_hold_min=5, episodes=1),
                dict(controller="coach", drift=True, drift_cooldown=5, episodes=1),
                dict(controller="coach", drift=True, drift_hold=9, drift_cooldown=-3,
                     episodes=1)):
        Config.schedule = [bad]
        with pytest.raises(ValueError, match="drift_hold"):
            collect.expand_schedule(Config)


def test_schedule_targets_per_metre_come_from_the_track_length(monkeypatch):
    asked = []
    monkeypatch.setattr(collect, "track_length", lambda track: asked.append(track) or 1000.0)

    class Config:
        base_seed, track, laps = 0, "zengarden", 2
        schedule = [dict(controller="learner", learner="dt:runs/x", beta=0.5,
                         target_per_metre=[0.3, 0.35], episodes=3),
                    dict(controller="learner", learner="dt:runs/x", target_per_metre=[0.4],
                         episodes=1)]

    specs = collect.expand_schedule(Config)
    assert [s.target_return for s in specs] == [600.0, 700.0, 600.0, 800.0]
    assert asked == ["zengarden"]  # read from the game once
    Config.schedule = [dict(controller="learner", learner="dt:runs/x", target_returns=[1],
                            target_per_metre=[0.3], episodes=1)]
    with pytest.raises(ValueError, match="not both"):
        collect.expand_schedule(Config)


def _collect(tmp_path, store, schedule, max_steps=80, workers=1, base_seed=0):
    path = write_collect_config(tmp_path / f"collect_{abs(hash((str(store), schedule)))}.py",
                                store, schedule, max_steps=max_steps, workers=workers,
                                base_seed=base_seed)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "collect.py", "--config", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600, env=env)


@pytest.mark.game
def test_closed_loop_collection_with_a_dt_learner(tmp_path, dt_workdir):
    store = tmp_path / "dagger"
    schedule = (f"[dict(controller='learner', learner='dt:{dt_workdir}', beta=0.5, "
                "target_returns=[300.0], perturb_max_steps=5, round=1, drift_sample=True, "
                "episodes=2)]")
    proc = _collect(tmp_path, store, schedule)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = episode_store.validate_store(store)
    assert len(report["valid"]) == 2 and not report["corrupt"]
    for episode in episode_store.EpisodeStore(store):
        meta = episode.meta
        assert meta["controller"] == "mixture" and meta["beta"] == 0.5 and meta["round"] == 1
        assert meta["learner"] == f"dt:{dt_workdir}" and meta["target_return"] == 300.0
        assert meta["learner_checkpoint"]["step"] == 1
        assert meta["learner_checkpoint"]["drift_sample"] is True  # its drift drawn, seeded
        acted = np.asarray(episode.array("expert_acted")).astype(bool)
        expert = np.asarray(episode.array("expert_actions"))
        executed = np.asarray(episode.actions)
        assert expert.shape == (80, 4) and 0.25 < acted.mean() < 0.75
        assert meta["expert_share"] == pytest.approx(acted.mean())
        # Where the coach acted (and no perturbation replaced it), its label was executed.
        start = meta["perturb_steps"] + 60  # well after the countdown and the perturbation
        np.testing.assert_array_equal(executed[start:][acted[start:]],
                                      expert[start:][acted[start:]])
    # Rerun: nothing left to do, nothing rewritten.
    again = _collect(tmp_path, store, schedule)
    assert again.returncode == 0 and "2 done, 0 to run" in again.stdout


@pytest.mark.game
def test_a_coach_group_can_start_from_the_protocols_perturbation(tmp_path):
    """perturb_max_steps in a coach group: each episode starts with its seed's random steering
    (jaxkart.evaluation.protocol.perturbation), recorded as executed and in the meta."""
    from jaxkart.evaluation.protocol import perturbation

    store = tmp_path / "start"
    schedule = ("[dict(controller='coach', drift=True, noise_level=0.0, drift_hold=16, "
                "drift_hold_min=16, drift_cooldown=6, perturb_max_steps=15, episodes=2)]")
    proc = _collect(tmp_path, store, schedule, max_steps=90, base_seed=28_000)
    assert proc.returncode == 0, proc.stderr[-3000:]
    episodes = list(episode_store.EpisodeStore(store))
    assert len(episodes) == 2
    for episode in episodes:
        steers = perturbation(episode.meta["seed"], 15)
        n, start = episode.meta["perturb_steps"], None
        assert n == len(steers) and episode.meta["drift_cooldown"] == 6
        actions = np.asarray(episode.actions)
        for t in range(len(actions) - n + 1):  # the perturbation: steer as drawn, full throttle
            if np.allclose(actions[t:t + n, 0], steers) and (actions[t:t + n, 1] == 1).all():
                start = t
                break
        assert start is not None and start > 20  # after the countdown
    assert not np.array_equal(*(np.asarray(e.actions) for e in episodes))  # two starts
    Config = type("Config", (), dict(base_seed=0, track="lighthouse", laps=1))
    for bad, message in (
            (dict(controller="coach", drift=True, perturb_max_steps=-1, episodes=1), ">= 0"),
            (dict(controller="ai", perturb_max_steps=5, episodes=1), "cannot be perturbed")):
        Config.schedule = [bad]
        with pytest.raises(ValueError, match=message):
            collect.expand_schedule(Config)


@pytest.mark.game
def test_episodes_are_bit_identical_whatever_process_collects_them(tmp_path):
    # Every race depends on its seed alone (frames included): episode 1 collected alone in a
    # fresh process equals episode 1 collected after episode 0 by the same worker.
    schedule = ("[dict(controller='coach', drift=True, noise_level=1.0, episodes=1), "
                "dict(controller='ai', episodes=1)]")
    both = tmp_path / "both"
    assert _collect(tmp_path, both, schedule, max_steps=70).returncode == 0
    single = tmp_path / "single"
    one = "[dict(controller='ai', episodes=1)]"
    assert _collect(tmp_path, single, one, max_steps=70, base_seed=1).returncode == 0
    a = episode_store.Episode.open(both / "episode_00001")
    b = episode_store.Episode.open(single / "episode_00000")
    for name in ("images", "velocity", "rotation", "actions", "rewards", "aim_points"):
        np.testing.assert_array_equal(np.asarray(a.array(name)), np.asarray(b.array(name)),
                                      err_msg=name)
