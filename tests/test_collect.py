"""Collection against the real game: valid rendered episodes, resumption after kill -9, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import write_collect_config

from jaxkart import collect as collect_lib
from jaxkart import episode_store

ROOT = Path(__file__).parent.parent
SCHEDULE_4 = ("[dict(controller='coach', drift=True, noise_level=0.0, episodes=1), "
              "dict(controller='coach', drift=False, noise_level=1.0, episodes=1), "
              "dict(controller='ai', episodes=1), "
              "dict(controller='coach', drift=True, noise_level=0.5, episodes=1)]")


def collect_command(store, *extra):
    return [sys.executable, "collect.py", "--config", "configs/collect_small.py",
            f"--config.store={store}", *extra]


def write_schedule_config(tmp_path, store, max_steps, render=True, schedule=SCHEDULE_4):
    """A collection config file for the test (ml_collections config flags can't set lists)."""
    path = tmp_path / f"collect_test_{abs(hash((str(store), max_steps, schedule)))}.py"
    return write_collect_config(path, store, schedule, max_steps=max_steps, render=render)


def run_collect(config_path, timeout=600, **kwargs):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "collect.py", "--config", str(config_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env,
                          **kwargs)


def test_expand_schedule_paper_config():
    from configs import collect_paper

    specs = collect_lib.expand_schedule(collect_paper.get_config())
    assert len(specs) == 150
    assert sum(s.drift for s in specs) == 75
    levels = [s.noise_level for s in specs if s.drift]
    assert (levels.count(0.0), levels.count(0.5), levels.count(1.0)) == (15, 30, 30)
    assert len({s.seed for s in specs}) == 150


@pytest.mark.game
def test_short_rendered_collection_produces_valid_episodes(tmp_path):
    store = tmp_path / "store"
    config = write_schedule_config(tmp_path, store, max_steps=60)
    proc = run_collect(config)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = episode_store.validate_store(store)
    assert len(report["valid"]) == 4 and not report["corrupt"] and not report["partial"]
    episodes = list(episode_store.EpisodeStore(store))
    for ep in episodes:
        assert len(ep) == 60 and ep.meta["truncated"]
        assert ep.images.shape == (60, 96, 128, 3) and ep.images.dtype == np.uint8
        assert ep.images[-1].std() > 10
        np.testing.assert_allclose(ep.returns_to_go, np.cumsum(ep.rewards[::-1])[::-1],
                                   atol=1e-3)
    ai = [ep for ep in episodes if ep.meta["controller"] == "ai"][0]
    assert ai.actions[-20:, 1].max() > 0, "the AI's recorded actions accelerate"
    validate = subprocess.run([sys.executable, "collect.py", "--validate", str(store)],
                              cwd=ROOT, capture_output=True, text=True)
    assert validate.returncode == 0 and "4 valid episodes" in validate.stdout
    # Rerunning a finished schedule runs nothing and changes nothing.
    before = {ep.name: os.stat(ep.path / "images.npy").st_ino for ep in episodes}
    again = run_collect(config)
    assert again.returncode == 0 and "0 to run" in again.stdout
    assert before == {ep.name: os.stat(ep.path / "images.npy").st_ino
                      for ep in episode_store.EpisodeStore(store)}


def _wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.game
@pytest.mark.slow
def test_resume_after_kill_9_of_main_process(tmp_path):
    store = tmp_path / "store"
    config = write_schedule_config(tmp_path, store, max_steps=120)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "collect.py", "--config", str(config)], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: len(episode_store.finished_episode_names(store)) >= 1, 400,
              "a first episode")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = episode_store.finished_episode_names(store)
    assert 1 <= len(first) < 4, "killed mid-way"
    inodes = {name: os.stat(store / name / "meta.json").st_ino for name in first}
    time.sleep(1.0)  # the workers die with the main process (parent-death signal)
    proc = run_collect(config)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = episode_store.validate_store(store)
    assert len(report["valid"]) == 4 and not report["corrupt"] and not report["partial"]
    # Finished episodes were kept, not redone.
    assert inodes == {name: os.stat(store / name / "meta.json").st_ino for name in first}


@pytest.mark.game
@pytest.mark.slow
def test_killed_worker_is_replaced_and_its_episode_redone(tmp_path):
    store = tmp_path / "store"
    config = write_schedule_config(tmp_path, store, max_steps=200)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "collect.py", "--config", str(config)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def children(pid, pattern):
        out = subprocess.run(["pgrep", "-P", str(pid), "-f", pattern],
                             capture_output=True, text=True).stdout.split()
        return [int(p) for p in out]

    def playing_workers():
        # Pool workers run `spawn_main` (the resource tracker, also a child, does not); a
        # worker with an Xvfb child is inside run_episode: it starts its game there.
        return [w for w in children(proc.pid, "spawn_main") if children(w, "Xvfb")]

    playing = []
    _wait_for(lambda: playing.extend(playing_workers()) or playing, 120,
              "a worker playing an episode")
    os.kill(playing[0], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    assert "redoing" in stdout + stderr
    report = episode_store.validate_store(store)
    assert len(report["valid"]) == 4 and not report["corrupt"] and not report["partial"]


def test_changed_schedule_is_refused_and_nothing_lost(tmp_path):
    store = tmp_path / "store"
    config = write_schedule_config(tmp_path, store, max_steps=50, render=False)
    assert run_collect(config).returncode == 0
    names = episode_store.finished_episode_names(store)
    other = write_schedule_config(tmp_path, store, max_steps=70, render=False)
    proc = run_collect(other)
    assert proc.returncode != 0
    assert "different schedule" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert episode_store.finished_episode_names(store) == names
    assert json.loads((store / "collection.json").read_text())["race"]["max_steps"] == 50


def test_unknown_controller_is_a_one_line_error(tmp_path):
    config = write_schedule_config(tmp_path, tmp_path / "s", 50, render=False,
                                   schedule="[dict(controller='robot', episodes=1)]")
    proc = run_collect(config)
    assert proc.returncode != 0 and "unknown controller 'robot'" in proc.stderr
    assert not (tmp_path / "s").exists()


def _store_arrays(store):
    """{episode: {array: ndarray}} and the metas (without timings) of a store."""
    out = {}
    for name in episode_store.finished_episode_names(store):
        arrays = {p.stem: np.load(p, allow_pickle=False)
                  for p in sorted((store / name).glob("*.npy"))}
        meta = episode_store.read_meta(store / name)
        out[name] = (arrays, {k: v for k, v in meta.items() if not k.endswith("_s")})
    return out


@pytest.mark.game
def test_two_shards_in_parallel_fill_one_store_as_one_collection(tmp_path):
    """Shards 0/2 and 1/2, run side by side, give exactly the episodes of one unsharded run:
    the same names and seeds, bit-identical arrays (frames included), no duplicates."""
    schedule = ("[dict(controller='coach', drift=True, noise_level=1.0, episodes=3), "
                "dict(controller='ai', episodes=1)]")
    whole, shared = tmp_path / "whole", tmp_path / "shared"
    one = write_collect_config(tmp_path / "one.py", whole, schedule, max_steps=70, workers=1)
    both = write_collect_config(tmp_path / "both.py", shared, schedule, max_steps=70, workers=1)
    assert run_collect(one).returncode == 0
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "collect.py", "--config", str(both),
                               f"--shard={i}/2"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-500:] for o in outs]
    assert "shard 0/2: 2 of them" in outs[0][0] and "shard 1/2: 2 of them" in outs[1][0]
    a, b = _store_arrays(whole), _store_arrays(shared)
    assert sorted(a) == sorted(b) == [episode_store.episode_name(i) for i in range(4)]
    for name in a:
        assert a[name][1] == b[name][1], name
        assert a[name][0].keys() == b[name][0].keys()
        for key in a[name][0]:
            np.testing.assert_array_equal(a[name][0][key], b[name][0][key], err_msg=name + key)
    assert not [p for p in shared.iterdir() if ".tmp-" in p.name]
    # A rerun of a finished shard runs nothing; a bad shard is one line and writes nothing.
    again = subprocess.run([sys.executable, "collect.py", "--config", str(both), "--shard=1/2"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "2 done, 0 to run" in again.stdout
    bad = subprocess.run([sys.executable, "collect.py", "--config", str(one), "--shard=2/2"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--shard must be i/n" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
