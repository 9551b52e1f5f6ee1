"""The episode store: atomic writes, memory-mapped windows, validation of bad files."""

from __future__ import annotations

import numpy as np
import pytest

from jaxkart import episode_store
from tests.conftest import write_synthetic_store


def test_returns_to_go_match_a_plain_loop():
    rewards = np.random.default_rng(0).normal(size=257).astype(np.float32)
    plain = [sum(float(r) for r in rewards[t:]) for t in range(len(rewards))]
    np.testing.assert_allclose(episode_store.returns_to_go(rewards), plain, rtol=1e-5, atol=1e-4)


def test_round_trip_and_memory_mapped_window(synthetic_store):
    store = episode_store.EpisodeStore(synthetic_store)
    assert len(store) == 6
    ep = store[0]
    assert isinstance(ep.images, np.memmap) and ep.images.shape[1:] == (96, 128, 3)
    window = np.asarray(ep.images[5:9])  # reads 4 frames, not the episode
    assert window.shape == (4, 96, 128, 3)
    np.testing.assert_allclose(ep.returns_to_go, episode_store.returns_to_go(ep.rewards))
    assert ep.meta["steps"] == len(ep) == len(ep.rewards)


def test_refuses_to_overwrite(synthetic_store):
    ep = episode_store.EpisodeStore(synthetic_store)[0]
    with pytest.raises(FileExistsError):
        episode_store.write_episode(synthetic_store, ep.name,
                                    {k: ep.array(k) for k in ep.meta["arrays"]}, ep.meta)


def test_validate_reports_corrupt_and_partial_without_crashing(tmp_path):
    store = write_synthetic_store(tmp_path / "store", num_episodes=4)
    names = episode_store.finished_episode_names(store)
    # Truncated array file.
    path = store / names[0] / "images.npy"
    path.write_bytes(path.read_bytes()[:1000])
    # Returns-to-go that do not match the rewards.
    rtg = np.load(store / names[1] / "returns_to_go.npy")
    np.save(store / names[1] / "returns_to_go.npy", rtg + 5)
    # Garbage meta.json.
    (store / names[2] / "meta.json").write_text("{not json")
    # An interrupted write.
    (store / ".episode_00009.tmp-1-abc").mkdir()
    report = episode_store.validate_store(store)
    assert report["valid"] == [names[3]]
    assert set(report["corrupt"]) == set(names[:3])
    assert report["partial"] == [".episode_00009.tmp-1-abc"]
    # Readers and resumption ignore and remove the partial entry.
    assert episode_store.remove_partial_episodes(store) == [".episode_00009.tmp-1-abc"]
    assert episode_store.validate_store(store)["partial"] == []


def test_pickled_arrays_are_rejected(tmp_path):
    store = write_synthetic_store(tmp_path / "store", num_episodes=1)
    name = episode_store.finished_episode_names(store)[0]
    np.save(store / name / "velocity.npy", np.array([object()] * 3), allow_pickle=True)
    problems = episode_store.check_episode(store / name)
    assert any("velocity.npy" in p for p in problems)


def test_cap_progress_and_repair_are_exact_and_idempotent(tmp_path, monkeypatch):
    from jaxkart import collect

    rewards = np.array([-1.0, 4.0, 2.0, -1.0, 880.5, 3.0], np.float32)  # progress 0,5,8,8,889.5
    capped = episode_store.cap_progress(rewards, limit=10.0)
    np.testing.assert_allclose(capped, [-1.0, 4.0, 2.0, -1.0, 1.0, -1.0])
    np.testing.assert_array_equal(episode_store.cap_progress(rewards, 1e6), rewards)

    store = tmp_path / "store"
    base = dict(images=np.zeros((6, 4, 4, 3), np.uint8), velocity=np.zeros((6, 3), np.float32),
                rotation=np.zeros((6, 4), np.float32), actions=np.zeros((6, 4), np.float32))
    episode_store.write_episode(store, "episode_00000", dict(base, rewards=rewards),
                                dict(track="t", laps=1, distance=889.5, finished=True,
                                     **{"return": float(rewards.sum())}))
    ok = np.array([-1.0, 1.0, 1.0, 0.0, 0.0, 0.0], np.float32)  # never reaches the cap
    episode_store.write_episode(store, "episode_00001", dict(base, rewards=ok),
                                dict(track="t", laps=1, distance=9.0, finished=True,
                                     **{"return": float(ok.sum())}))
    monkeypatch.setattr(collect, "track_length", lambda track: 10.0)
    assert collect.repair_rewards(str(store)) == 0
    fixed = episode_store.EpisodeStore(store)[0]
    np.testing.assert_allclose(fixed.rewards, capped)
    np.testing.assert_allclose(fixed.returns_to_go, episode_store.returns_to_go(capped))
    assert fixed.meta["return"] == pytest.approx(float(capped.sum()))
    assert fixed.meta["distance"] == 10.0 and fixed.meta["progress_cap"] == 10.0
    untouched = episode_store.EpisodeStore(store)[1]
    np.testing.assert_array_equal(untouched.rewards, ok)
    assert episode_store.validate_store(store)["corrupt"] == {}
    monkeypatch.setattr(collect, "track_length", lambda track: 1.0)  # a rerun changes nothing
    assert collect.repair_rewards(str(store)) == 0
    np.testing.assert_allclose(episode_store.EpisodeStore(store)[0].rewards, capped)
    assert collect.repair_rewards(str(tmp_path / "missing")) == 2
