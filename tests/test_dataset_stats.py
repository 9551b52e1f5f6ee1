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
