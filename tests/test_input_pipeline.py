"""The input pipeline against plain Python loops: windows, padding, returns-to-go, batching,
determinism by seed, worker processes and checkpointable iterator state."""

from __future__ import annotations

import collections

import numpy as np
import pytest
from conftest import write_synthetic_store

from configs import default
from jaxkart import episode_store, input_pipeline

SMALL_IMAGES = (12, 16, 3)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """5 episodes of 9-14 steps with small images."""
    return write_synthetic_store(tmp_path_factory.mktemp("pipeline") / "store", num_episodes=5,
                                 min_steps=9, max_steps=14, image_shape=SMALL_IMAGES, seed=1)


@pytest.fixture(scope="module")
def episodes(store):
    return input_pipeline.list_episodes(store)


def expected_sequence(episode: episode_store.Episode, start: int, stop: int, length: int,
                      pad_side: str) -> dict[str, np.ndarray]:
    """What a padded example must hold, built step by step."""
    out = {
        "images": np.zeros((length, *SMALL_IMAGES), np.uint8),
        "velocity": np.zeros((length, 3), np.float32),
        "rotation": np.zeros((length, 4), np.float32),
        "actions": np.zeros((length, 4), np.float32),
        "returns_to_go": np.zeros(length, np.float32),
        "timesteps": np.zeros(length, np.int32),
        "mask": np.zeros(length, bool),
    }
    rewards = [float(r) for r in episode.rewards]
    offset = 0 if pad_side == "right" else length - (stop - start)
    for i, t in enumerate(range(start, stop)):
        slot = offset + i
        out["images"][slot] = episode.images[t]
        out["velocity"][slot] = episode.velocity[t]
        out["rotation"][slot] = episode.rotation[t]
        out["actions"][slot] = episode.actions[t]
        rtg = 0.0
        for r in rewards[t:]:  # suffix sum, including step t
            rtg += r
        out["returns_to_go"][slot] = rtg
        out["timesteps"][slot] = t
        out["mask"][slot] = True
    return out


def assert_example_equal(example, expected):
    assert set(example) == set(expected)
    for key in expected:
        assert example[key].shape == expected[key].shape, key
        assert example[key].dtype == expected[key].dtype, key
        if key == "returns_to_go":
            np.testing.assert_allclose(example[key], expected[key], rtol=1e-5, atol=1e-3)
        else:
            np.testing.assert_array_equal(example[key], expected[key], err_msg=key)


def test_split_is_fixed_by_seed_disjoint_and_80_20():
    refs = [input_pipeline.EpisodeRef("s", f"episode_{i:05d}", 10) for i in range(20)]
    train, val = input_pipeline.split_episodes(refs, 0.2, seed=0)
    assert len(val) == 4 and len(train) == 16
    assert {e.name for e in train} | {e.name for e in val} == {e.name for e in refs}
    assert not {e.name for e in train} & {e.name for e in val}
    assert input_pipeline.split_episodes(refs, 0.2, seed=0) == (train, val)
    assert input_pipeline.split_episodes(refs, 0.2, seed=1)[1] != val
    _, tiny_val = input_pipeline.split_episodes(refs[:2], 0.2, seed=0)
    assert len(tiny_val) == 1  # both sides get one


@pytest.mark.parametrize("pad_side", ["right", "left"])
def test_sliding_windows_match_a_plain_loop(store, episodes, pad_side):
    length = 4
    windows = input_pipeline.sliding_windows(episodes, length)
    source = input_pipeline.SequenceSource(episodes, windows, length, pad_side)
    assert len(source) == sum(e.steps for e in episodes)
    i = 0
    for index, ref in enumerate(episodes):
        episode = episode_store.Episode.open(ref.path)
        for t in range(len(episode)):  # the window ending at each step
            start = max(0, t - length + 1)
            assert windows[i] == (index, start, t + 1)
            assert_example_equal(source[i], expected_sequence(episode, start, t + 1, length,
                                                              pad_side))
            i += 1


def test_whole_episodes_padded_and_long_episodes(store, episodes):
    length = 16
    windows = input_pipeline.episode_windows(episodes, length)
    source = input_pipeline.SequenceSource(episodes, windows, length, "right")
    for i, ref in enumerate(episodes):
        episode = episode_store.Episode.open(ref.path)
        assert_example_equal(source[i], expected_sequence(episode, 0, len(episode), length,
                                                          "right"))
    short = 10
    with pytest.raises(input_pipeline.DataError, match="more than the context length"):
        input_pipeline.episode_windows(episodes, short)
    kept = input_pipeline.episode_windows(episodes, short, "skip")
    assert [episodes[i].steps for i, _, _ in kept] == [e.steps for e in episodes
                                                       if e.steps <= short]
    truncated = input_pipeline.episode_windows(episodes, short, "truncate")
    assert [stop for _, _, stop in truncated] == [min(e.steps, short) for e in episodes]


def test_tiled_validation_windows_cover_each_step_once(episodes):
    windows = input_pipeline.tiled_windows(episodes, 4)
    for index, ref in enumerate(episodes):
        steps = [t for i, start, stop in windows if i == index for t in range(start, stop)]
        assert steps == list(range(ref.steps))


def test_store_returns_to_go_match_a_plain_loop(store):
    for episode in episode_store.EpisodeStore(store):
        total, expected = 0.0, []
        for r in reversed([float(r) for r in episode.rewards]):
            total += r
            expected.append(total)
        np.testing.assert_allclose(episode.returns_to_go, expected[::-1], rtol=1e-5, atol=1e-3)


def _examples_of(batches):
    """(episode's first velocity value, timesteps) of every real example, to compare contents."""
    out = []
    for batch in batches:
        for b in range(len(batch["mask"])):
            if batch["mask"][b].any():
                out.append((batch["velocity"][b][batch["mask"][b]][0, 0].item(),
                            tuple(batch["timesteps"][b][batch["mask"][b]].tolist())))
    return out


def test_training_batches_stack_examples_and_cover_an_epoch(episodes):
    length, batch_size = 4, 3
    source = input_pipeline.SequenceSource(
        episodes, input_pipeline.sliding_windows(episodes, length), length)
    batches = list(input_pipeline.train_dataset(source, batch_size=batch_size, seed=0,
                                                num_epochs=1))
    assert len(batches) == len(source) // batch_size
    for batch in batches:
        assert batch["images"].shape == (batch_size, length, *SMALL_IMAGES)
        assert batch["mask"].shape == (batch_size, length) and batch["mask"].dtype == bool
    seen = _examples_of(batches)
    every = _examples_of([{k: v[None] for k, v in source[i].items()} for i in range(len(source))])
    assert len(set(seen)) == len(seen) and set(seen) <= set(every)  # an epoch: no repeats


def test_shuffle_is_deterministic_for_a_seed(episodes):
    source = input_pipeline.SequenceSource(episodes, input_pipeline.sliding_windows(episodes, 4), 4)

    def first(seed, n=6):
        iterator = iter(input_pipeline.train_dataset(source, batch_size=2, seed=seed))
        return [next(iterator)["timesteps"] for _ in range(n)]

    a, b, c = first(0), first(0), first(1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_iterator_state_resumes_the_same_stream(episodes):
    source = input_pipeline.FrameSource(episodes)
    make = lambda: iter(input_pipeline.train_dataset(  # noqa: E731
        source, batch_size=4, seed=3, horizontal_flip=True))
    iterator = make()
    for _ in range(5):
        next(iterator)
    state = iterator.get_state()
    expected = [next(iterator)["images"] for _ in range(4)]
    resumed = make()
    resumed.set_state(state)
    for want in expected:
        np.testing.assert_array_equal(next(resumed)["images"], want)


def test_workers_give_every_batch_in_the_same_order(episodes):
    length, batch_size = 4, 2
    source = input_pipeline.SequenceSource(
        episodes, input_pipeline.sliding_windows(episodes, length), length)
    in_process = list(input_pipeline.train_dataset(source, batch_size=batch_size, seed=0,
                                                   num_epochs=2))
    iterator = iter(input_pipeline.train_dataset(source, batch_size=batch_size, seed=0,
                                                 num_epochs=2, num_workers=2))
    with_workers = list(iterator)
    iterator.close()
    assert len(with_workers) == len(in_process) == 2 * (len(source) // batch_size)
    for a, b in zip(in_process, with_workers, strict=True):
        np.testing.assert_array_equal(a["timesteps"], b["timesteps"])
        np.testing.assert_array_equal(a["images"], b["images"])


def test_frames_flip_and_padded_eval_batches(episodes):
    source = input_pipeline.FrameSource(episodes)
    assert len(source) == sum(e.steps for e in episodes)
    flip = input_pipeline.HorizontalFlip()
    rng = np.random.default_rng(0)
    example = source[0]
    outcomes = [flip.random_map(dict(example), rng)["images"] for _ in range(20)]
    flipped = [np.array_equal(o, example["images"][:, ::-1]) for o in outcomes]
    kept = [np.array_equal(o, example["images"]) for o in outcomes]
    assert all(f or k for f, k in zip(flipped, kept, strict=True)) and any(flipped) and any(kept)

    batches = list(input_pipeline.eval_batches(source, batch_size=8))
    assert len(batches) == -(-len(source) // 8)
    assert all(b["images"].shape == (8, *SMALL_IMAGES) for b in batches)
    assert sum(int(b["mask"].sum()) for b in batches) == len(source)
    last = batches[-1]
    real = len(source) % 8 or 8
    assert last["mask"][:real].all() and not last["mask"][real:].any()
    assert not last["images"][real:].any()
    np.testing.assert_array_equal(batches[0]["images"][3], source[3]["images"])


def test_cached_embeddings_replace_images(episodes):
    table = {ref.key: np.random.default_rng(i).normal(size=(ref.steps, 5)).astype(np.float32)
             for i, ref in enumerate(episodes)}
    windows = input_pipeline.episode_windows(episodes, 16)
    source = input_pipeline.SequenceSource(episodes, windows, 16, "left", embeddings=table)
    example = source[1]
    assert "images" not in example and example["image_embeddings"].shape == (16, 5)
    steps = episodes[1].steps
    np.testing.assert_array_equal(example["image_embeddings"][16 - steps:], table[episodes[1].key])
    assert not example["image_embeddings"][:16 - steps].any()


def test_embedding_directory_read_from_many_threads(episodes, tmp_path):
    """A directory of embedding tables (the shared cache) read by 8 threads at once, as grain's
    reader threads do: every window right, each table opened once (np.load's header parsing
    is not thread-safe on CPython 3.11; the opens are serialised, the reads are not)."""
    from concurrent.futures import ThreadPoolExecutor

    table = {ref.key: np.random.default_rng(i).normal(size=(ref.steps, 5)).astype(np.float32)
             for i, ref in enumerate(episodes)}
    for key, value in table.items():
        np.save(tmp_path / f"{key}.npy", value)
    windows = input_pipeline.episode_windows(episodes, 16) * 50
    source = input_pipeline.SequenceSource(episodes, windows, 16, "left",
                                           embeddings=str(tmp_path))
    with ThreadPoolExecutor(8) as pool:
        examples = list(pool.map(source.__getitem__, range(len(windows))))
    for (index, start, stop), example in zip(windows, examples, strict=True):
        steps = stop - start
        np.testing.assert_array_equal(example["image_embeddings"][16 - steps:],
                                      table[episodes[index].key][start:stop])
    assert sorted(source._tables) == sorted(table)


def test_create_splits_from_config(store):
    config = default.get_config()
    config.data.store = str(store)
    config.model.image_shape = SMALL_IMAGES  # the store's frames
    config.data.window = "episode"
    config.model.context_length = 16
    splits = input_pipeline.create_splits(config)
    assert len(splits.train_episodes) == 4 and len(splits.val_episodes) == 1
    assert len(splits.train) == 4 and splits.train[0]["mask"].shape == (16,)
    config.data.pad_multiple = 5  # to the longest episode (<= 14 steps), rounded up: 10 or 15
    longest = max(e.steps for e in splits.train_episodes + splits.val_episodes)
    padded = input_pipeline.create_splits(config)
    assert padded.val[0]["mask"].shape == padded.train[0]["mask"].shape == (
        -(-longest // 5) * 5,) and longest <= 15
    config.data.pad_multiple = 0
    config.model.max_timestep = 10
    with pytest.raises(input_pipeline.DataError, match="max_timestep"):
        input_pipeline.create_splits(config)
    config.data.store = str(store) + "-missing"
    with pytest.raises(input_pipeline.DataError, match="does not exist"):
        input_pipeline.create_splits(config)
    config.data.store = str(store)
    config.data.episode_filter = "nodrift"  # the synthetic episodes all drift
    with pytest.raises(input_pipeline.DataError, match="no finished episodes"):
        input_pipeline.create_splits(config)


def test_top_fraction_keeps_the_best_training_episodes_by_return(store):
    config = default.get_config()
    config.data.store = str(store)
    config.model.image_shape = SMALL_IMAGES  # the store's frames
    config.data.val_fraction = 0.2
    all_train, all_val = input_pipeline.episode_splits(config)
    by_return = sorted(all_train, key=lambda e: -e.episode_return)
    config.data.top_fraction = 0.5
    train, val = input_pipeline.episode_splits(config)
    assert val == all_val  # validation is not filtered
    assert len(train) == 2 and {e.name for e in train} == {e.name for e in by_return[:2]}
    assert min(e.episode_return for e in train) >= max(e.episode_return for e in by_return[2:])
    store_returns = {e.name: e.meta["return"] for e in episode_store.EpisodeStore(store)}
    assert all(e.episode_return == store_returns[e.name] for e in train)
    config.data.top_fraction = 0.01  # at least one
    assert len(input_pipeline.episode_splits(config)[0]) == 1
    config.data.top_fraction = 0.0
    with pytest.raises(input_pipeline.DataError, match="top_fraction"):
        input_pipeline.episode_splits(config)


def test_top_exempt_stores_keep_every_training_episode_beside_the_best_of_the_others(
        store, tmp_path):
    other = write_synthetic_store(tmp_path / "rollouts", num_episodes=5, min_steps=9,
                                  max_steps=14, image_shape=SMALL_IMAGES, seed=2)
    config = default.get_config()
    config.data.store = f"{store},{other}/"  # a trailing slash names the same store
    config.model.image_shape = SMALL_IMAGES
    all_train, all_val = input_pipeline.episode_splits(config)
    config.data.top_fraction = 0.5
    ranked_both = input_pipeline.episode_splits(config)[0]
    config.data.top_exempt = str(other)
    train, val = input_pipeline.episode_splits(config)
    assert val == all_val
    first = [e for e in all_train if e.store == str(store)]
    rollouts = [e for e in all_train if e.store != str(store)]
    assert rollouts and [e for e in train if e.store != str(store)] == rollouts  # all kept
    best = input_pipeline.top_by_return(first, 0.5)
    assert [e for e in train if e.store == str(store)] == best and len(best) < len(first)
    assert train == [e for e in all_train if e in best or e in rollouts]  # the store order
    assert train != ranked_both
    config.data.top_exempt = str(tmp_path / "elsewhere")
    with pytest.raises(input_pipeline.DataError, match="top_exempt names .*elsewhere"):
        input_pipeline.episode_splits(config)


def test_upweight_repeats_the_best_episodes_windows_and_keeps_the_rest(store):
    config = default.get_config()
    config.data.store = str(store)
    config.model.image_shape = SMALL_IMAGES  # the store's frames
    config.data.val_fraction = 0.2
    config.model.context_length = 4
    plain = input_pipeline.create_splits(config)
    best = input_pipeline.top_by_return(plain.train_episodes, 0.5)  # 2 of 4 episodes
    best_index = {i for i, e in enumerate(plain.train_episodes) if e in best}
    config.data.upweight_fraction = 0.5
    config.data.upweight = 3
    mixed = input_pipeline.create_splits(config)
    assert mixed.train_episodes == plain.train_episodes  # every episode is kept
    assert mixed.val.windows == plain.val.windows  # validation is not weighted
    counts = collections.Counter(mixed.train.windows)
    assert set(counts) == set(plain.train.windows)
    assert all(counts[w] == (3 if w[0] in best_index else 1) for w in plain.train.windows)
    assert len(mixed.train) == len(plain.train) + 2 * sum(
        w[0] in best_index for w in plain.train.windows)
    config.data.upweight = 1  # off: the same windows
    assert input_pipeline.create_splits(config).train.windows == plain.train.windows
    for key, value, match in (("upweight", 0, "upweight must"), ("upweight", -1, "upweight must"),
                              ("upweight_fraction", 1.5, "upweight_fraction")):
        bad = config.copy_and_resolve_references()
        bad.data.upweight = 2
        bad.data[key] = value
        with pytest.raises(input_pipeline.DataError, match=match):
            input_pipeline.create_splits(bad)


def test_upweight_stores_rank_only_their_own_episodes_for_the_upweight(store, tmp_path):
    other = write_synthetic_store(tmp_path / "rollouts", num_episodes=6, min_steps=9,
                                  max_steps=14, image_shape=SMALL_IMAGES, seed=3)
    config = default.get_config()
    config.data.store = f"{store},{other}"
    config.model.image_shape = SMALL_IMAGES
    config.model.context_length = 4
    plain = input_pipeline.create_splits(config)
    by_store = {s: [e for e in plain.train_episodes if e.store == str(s)] for s in (store, other)}
    # the store whose best laps are the lower: ranking every episode would pick the other's
    ranked = min(by_store, key=lambda s: max(e.episode_return for e in by_store[s]))
    best = input_pipeline.top_by_return(by_store[ranked], 0.5)
    overall = input_pipeline.top_by_return(plain.train_episodes, len(best) / len(
        plain.train_episodes))
    assert best and not set(best) & set(overall)
    index = {i for i, e in enumerate(plain.train_episodes) if e in best}
    config.data.upweight_fraction, config.data.upweight = 0.5, 4
    config.data.upweight_stores = f"{ranked}/"  # a trailing slash names the same store
    counts = collections.Counter(input_pipeline.create_splits(config).train.windows)
    assert set(counts) == set(plain.train.windows)
    assert all(counts[w] == (4 if w[0] in index else 1) for w in plain.train.windows)
    config.data.upweight_stores = str(tmp_path / "elsewhere")
    with pytest.raises(input_pipeline.DataError, match="upweight_stores names .*elsewhere"):
        input_pipeline.create_splits(config)


def _write_progress_episodes(store_dir, speeds_and_steps):
    """Episodes whose kart moves `speed` metres every step for `steps` steps (rewards speed - 1)."""
    for i, (speed, steps) in enumerate(speeds_and_steps):
        rewards = np.full(steps, speed - 1.0, np.float32)
        arrays = dict(images=np.zeros((steps, *SMALL_IMAGES), np.uint8),
                      velocity=np.zeros((steps, 3), np.float32),
                      rotation=np.zeros((steps, 4), np.float32),
                      actions=np.zeros((steps, 4), np.float32), rewards=rewards)
        meta = dict(controller="synthetic", drift=True, noise_level=0.0, seed=i, track="t",
                    laps=1, finished=True, rescues=0, **{"return": float(rewards.sum())})
        episode_store.write_episode(store_dir, episode_store.episode_name(i), arrays, meta)
    return input_pipeline.list_episodes(store_dir)


def test_advantage_weights_favour_the_steps_followed_by_faster_driving(tmp_path):
    # 40 m laps at 2, 1 and 1 m/step, and one that stops after 10 m (never finishes).
    episodes = _write_progress_episodes(tmp_path / "s", [(2.0, 20), (1.0, 40), (1.0, 40),
                                                          (0.5, 20)])
    weights = input_pipeline.advantage_weights(episodes, horizon=10.0, beta=2.0,
                                               max_weight=100.0, bin_size=5.0)
    fast, slow, _, stopped = (weights[e.key] for e in episodes)
    assert [len(w) for w in (fast, slow, stopped)] == [20, 40, 20]
    assert np.isclose(np.mean(np.concatenate(list(weights.values()))), 1.0)
    # At the start the fast lap covers 10 m in 5 steps, the median lap (1 m/step) in 10:
    # A = 5 steps, so its weight is e^2.5 times the median lap's (A = 0).
    assert fast[0] / slow[0] == pytest.approx(np.exp(2.5), rel=1e-5)
    assert np.all(fast[:10] > slow[0]) and np.allclose(slow[:30], slow[0])
    # The stopped episode covers its first 10 m in its 20 steps, and never the next 10 m from
    # anywhere after its first step: those steps weigh nothing.
    assert stopped[0] > 0 and np.all(stopped[1:] == 0)
    capped = input_pipeline.advantage_weights(episodes, horizon=10.0, beta=2.0, max_weight=2.0)
    ratio = capped[episodes[0].key][0] / capped[episodes[1].key][0]
    assert ratio == pytest.approx(2.0, rel=1e-5)  # e^2.5 before the cap
    with pytest.raises(input_pipeline.DataError, match="advantage_beta"):
        input_pipeline.advantage_weights(episodes, horizon=10.0, beta=0.0, max_weight=2.0)


def test_advantage_weighted_training_batches_carry_the_weights_and_validation_none(store):
    config = default.get_config()
    config.data.store = str(store)
    config.model.image_shape = SMALL_IMAGES
    config.model.context_length = 4
    config.data.advantage_horizon = 5.0
    splits = input_pipeline.create_splits(config)
    weights = input_pipeline.advantage_weights(splits.train_episodes, 5.0, 2.0, 20.0)
    for i in (0, len(splits.train) - 1):
        index, start, stop = splits.train.windows[i]
        example = splits.train[i]
        key = splits.train_episodes[index].key
        assert np.array_equal(example["loss_weights"][example["mask"]], weights[key][start:stop])
        assert np.all(example["loss_weights"][~example["mask"]] == 0)
    assert "loss_weights" not in splits.val[0]


def test_drift_decision_weights_keep_the_onsets_and_drop_what_the_macro_dictates():
    drift = np.array([0, 1, 1, 1, 0, 0, 1, 1, 1, 0, 0, 0, 1, 0, 0], np.float32)
    weights = input_pipeline.drift_decision_weights(drift, 3, 2, 5.0)
    # Onsets at 1 (its hold 2-3, cooldown 4-5: 0), 6 (hold 7-8, cooldown 9-10) and 12 (the
    # episode ends in its hold); every free step without a drift weighs 1.
    np.testing.assert_array_equal(weights, [1, 5, 0, 0, 0, 0, 5, 0, 0, 0, 0, 1, 5, 0, 0])
    # A drift in the cooldown's place would be a data error; the macro still dictates it.
    np.testing.assert_array_equal(
        input_pipeline.drift_decision_weights(np.array([1, 1, 1, 0, 1, 0]), 2, 2, 3.0),
        [3, 0, 0, 0, 3, 0])
    # No macro in the episode's meta: the coach's own drifts, every step weighs 1.
    assert np.all(input_pipeline.drift_decision_weights(drift, 0, 0, 5.0) == 1)


def test_drift_weights_reach_the_batches_from_each_episodes_own_macro(tmp_path):
    rng = np.random.default_rng(0)
    for i, (hold, cooldown) in enumerate([(3, 2), (0, 0)]):
        steps = 12
        actions = np.zeros((steps, 4), np.float32)
        actions[[2, 3, 4, 8], 2] = 1.0  # held from step 2; a second drift at step 8
        arrays = dict(images=rng.integers(0, 256, (steps, 8, 8, 3), dtype=np.uint8),
                      velocity=np.zeros((steps, 3), np.float32),
                      rotation=np.zeros((steps, 4), np.float32), actions=actions,
                      rewards=np.ones(steps, np.float32), aim_points=np.zeros((steps, 2),
                                                                              np.float32))
        meta = dict(controller="coach", drift=True, noise_level=0.0, seed=i, track="t", laps=1,
                    finished=True, rescues=0, hold_steps=hold, cooldown_steps=cooldown,
                    **{"return": float(steps)})
        episode_store.write_episode(tmp_path, episode_store.episode_name(i), arrays, meta)
    episodes = input_pipeline.list_episodes(str(tmp_path))
    windows = [(0, 0, 12), (1, 0, 12), (0, 6, 12)]
    source = input_pipeline.SequenceSource(episodes, windows, 12, drift_onset_weight=4.0)
    held, plain, late = (source[i] for i in range(3))
    np.testing.assert_array_equal(held["drift_weights"],
                                  [1, 1, 4, 0, 0, 0, 0, 1, 4, 0, 0, 0])
    assert np.all(plain["drift_weights"] == 1)
    np.testing.assert_array_equal(late["drift_weights"], [0, 1, 4, 0, 0, 0] + [0] * 6)
    assert "drift_weights" not in input_pipeline.SequenceSource(episodes, windows, 12)[0]
    with pytest.raises(input_pipeline.DataError, match="drift_onset_weight"):
        input_pipeline.SequenceSource(episodes, windows, 12, drift_onset_weight=-1.0)
