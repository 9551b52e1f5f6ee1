"""python -m jaxkart.dataset_stats: steps, returns and the kart's top speed per setting; where drifts start along the track."""

from __future__ import annotations

import numpy as np

from jaxkart import dataset_stats, episode_store


def test_rows_count_episodes_and_report_the_top_speed(synthetic_store):
    speeds = []
    for ep in episode_store.EpisodeStore(synthetic_store):
        speeds.append(float(np.linalg.norm(ep.array("velocity"), axis=-1).max()))
    rows = dataset_stats.store_rows(str(synthetic_store))
    whole = rows[-1]
    assert whole["controller"] == "all" and whole["episodes"] == 6 and whole["finished"] == 6
    assert whole["max_speed_max"] == max(speeds)
    assert whole["max_speed_median"] == np.median(speeds)
    table = dataset_stats.markdown(rows)
    assert "top speed max (m/s)" in table and f"{max(speeds):.1f}" in table
    assert table.splitlines()[1].count("|---") == len(table.splitlines()[0].split("|")) - 2
    throttle = np.concatenate([ep.array("actions")[:, 1]
                               for ep in episode_store.EpisodeStore(synthetic_store)])
    assert np.isclose(whole["throttle_mean"], throttle.mean())
    assert np.isclose(whole["below_full"], (throttle < 0.99).mean())
    assert "steps below full throttle" in table and f"{throttle.mean():.3f}" in table


def test_cli_refuses_a_missing_store(tmp_path, capsys):
    assert dataset_stats.main([str(tmp_path / "nope")]) == 2
    assert "error" in capsys.readouterr().err


def test_rows_split_by_a_binned_meta_field(synthetic_store):
    steps = {}
    for ep in episode_store.EpisodeStore(synthetic_store):
        steps[ep.meta["seed"]] = ep.meta["steps"]
    rows = dataset_stats.store_rows(str(synthetic_store), dataset_stats.parse_by("seed:2"))
    split = [r for r in rows if r["controller"] != "all"]
    assert sum(r["episodes"] for r in split) == 6 and rows[-1]["episodes"] == 6
    # seeds 0..5 in bins of 2: 0-1, 2-3, 4-5, each with its episodes' steps
    for r in split:
        low, high = (int(x) for x in r["seed"].split("-"))
        assert r["seed"] in ("0-1", "2-3", "4-5") and high == low + 1
        inside = [steps[i] for i in (low, high) if i in steps]
        assert r["steps_best"] == min(inside)
    table = dataset_stats.markdown(rows, "seed")
    assert "| seed |" in table.splitlines()[0]


def test_cli_by_refuses_a_bad_width(synthetic_store, capsys):
    assert dataset_stats.main([str(synthetic_store), "--by", "hold_steps:x"]) == 2
    assert "--by takes" in capsys.readouterr().err
    assert dataset_stats.main([str(synthetic_store), "--by"]) == 2


def _lap(drift_steps, expert_drift_steps=None, steps=40):
    """A lap of 2 m per step (reward 1 = 2 m - 1), drifting at the given steps."""
    actions = np.zeros((steps, 4), np.float32)
    actions[list(drift_steps), 2] = 1.0
    arrays = dict(images=np.zeros((steps, 96, 128, 3), np.uint8),
                  velocity=np.zeros((steps, 3), np.float32),
                  rotation=np.zeros((steps, 4), np.float32), actions=actions,
                  rewards=np.ones(steps, np.float32), aim_points=np.zeros((steps, 2), np.float32))
    if expert_drift_steps is not None:
        expert = np.zeros_like(actions)
        expert[list(expert_drift_steps), 2] = 1.0
        arrays.update(expert_actions=expert, expert_acted=np.zeros(steps, np.uint8))
    return arrays


def test_onsets_place_each_drift_start_on_the_track_executed_and_labelled(tmp_path, capsys):
    store = tmp_path / "s"
    # drift held over steps 5-9 (metres 12, a start at 10-19 m) and a start at step 30 (62 m);
    # the coach's labels start one at step 20 (42 m) instead of 30
    for i in range(4):
        episode_store.write_episode(store, f"episode_{i:05d}",
                                    _lap(range(5, 10) if i else [*range(5, 10), 30],
                                         [*range(5, 10), 20]), {"drift": True, "return": 1.0})
    rows = {r["from_m"]: r for r in dataset_stats.onset_rows(str(store), 20)}
    assert set(rows) == {0, 40, 60}  # stretches 0-20, 40-60, 60-80 m
    assert rows[0]["executed"] == 1.0 and rows[0]["coach_labels"] == 1.0
    assert rows[60]["executed"] == 0.25 and rows[60]["coach_labels"] == 0.0
    assert rows[40]["executed"] == 0.0 and rows[40]["coach_labels"] == 1.0
    assert dataset_stats.main([str(store), "--onsets", "20"]) == 0
    out = capsys.readouterr().out
    assert "| 40-60 | 4 | 0% | 100% |" in out and "| 60-80 | 4 | 25% | 0% |" in out
    assert dataset_stats.main([str(store), "--onsets", "-3"]) == 2
    assert "--onsets needs" in capsys.readouterr().err
