"""python -m jaxkart.dataset_stats: steps, returns and the kart's top speed per setting."""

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
