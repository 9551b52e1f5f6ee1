"""The environment against the real game (headless), each check in its own process (marked
`game`), and the track's drive graph behind the exact aim point on synthetic paths (no game)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PROBE = Path(__file__).with_name("game_probe.py")
ROOT = PROBE.parent.parent


def probe(name: str, env: dict | None = None, timeout: float = 600, **kwargs) -> dict:
    """Runs tests/game_probe.py NAME in a fresh process and returns its JSON result.

    A probe whose game died of a signal is run once more: under heavy load (two test processes
    beside each other) the game itself has crashed ("double free or corruption", SIGABRT) once
    in three full suites, as evaluation and collection workers' games sometimes do (they retry too,
    jaxkart.workers). Any other failure, or a second crash, fails the test.
    """
    full_env = dict(os.environ, **(env or {}))
    command = [sys.executable, str(PROBE), name, json.dumps(kwargs)]
    proc = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=full_env)
    if proc.returncode < 0:
        print(f"probe {name}: the game died of signal {-proc.returncode} ({proc.stderr[-200:]!r});"
              f" once more")
        proc = subprocess.run(command, cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout, env=full_env)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"probe {name} failed:\n{proc.stdout}\n{proc.stderr}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.mark.game
@pytest.mark.parametrize("render,flat", [(False, False), (True, False), (True, True)],
                         ids=["no_render", "render", "flat_actions"])
def test_gymnasium_check_env_passes(render, flat):
    # Gymnasium's own checker, its reset(seed=...) determinism checks included: with
    # rendering those compare frames, which only hold on the game's step clock.
    result = probe("check_env", render=render, flat=flat)
    assert result["error"] is None, result["error"]
    if flat:
        assert result["action_space"].startswith("Box(")


@pytest.mark.game
def test_a_gl_error_left_by_the_game_does_not_fail_the_frame_read():
    # CI once failed check_env with GL_INVALID_OPERATION raised by glPixelStorei, a call that
    # cannot raise it: PyOpenGL reports whatever error is pending, and the game's drawing had left
    # one. The control shows a pending error does fail a checked call; read_frame clears it first
    # and reads the frame the game drew.
    result = probe("stale_gl_error")
    assert result["control"] == 0x0501  # GL_INVALID_VALUE, from the unchecked call before it
    assert result["error"] is None, result["error"]
    assert result["same_frame"] and result["frame_std"] > 1.0


@pytest.mark.game
def test_check_env_fails_on_the_wall_clock():
    # The control: with the scenery animated by the wall clock (the game's own behaviour),
    # check_env's seed-determinism check fails, so the test above can fail.
    # The failure names what differed (which reset, which entry, how many elements): the frames.
    result = probe("check_env", env={"JAXKART_WALL_CLOCK": "1"}, render=True)
    assert result["error"] is not None and "deterministic" in result["error"]
    assert "(seed 123): image " in result["error"], result["error"]


@pytest.mark.game
def test_rendered_lap_frames_are_bit_identical(tmp_path):
    # A whole rendered lap, twice in one process and once in another: every frame equal.
    first = probe("lap_frames", laps_in_process=2, out=str(tmp_path / "a.npy"))
    assert first["finished"] and first["steps"][0] == first["steps"][1]
    assert 550 < first["steps"][0] < 700
    assert first["identical"] == [True, True], first["differing_frames"]
    second = probe("lap_frames", laps_in_process=1, out=str(tmp_path / "b.npy"))
    a = np.load(tmp_path / "a.npy", allow_pickle=False)
    b = np.load(tmp_path / "b.npy", allow_pickle=False)
    assert second["steps"] == first["steps"][:1] and a.shape == b.shape
    assert (a == b).all(), f"{int((a != b).any(axis=(1, 2, 3)).sum())} frames differ"


@pytest.mark.game
def test_spaces_start_no_game():
    result = probe("spaces_only")
    assert result["game_mode"] is None and not result["display"]
    assert "image" in result["observation_space"]


@pytest.mark.game
def test_track_list_from_assets_matches_the_game():
    result = probe("track_lists")
    assert result["assets"] == result["game"] and "lighthouse" in result["assets"]
    kinds = result["kinds"]
    assert kinds["lighthouse"] == "race" and kinds["soccer_field"] == "soccer"
    assert kinds["battleisland"] == "arena" and kinds["introcutscene"] == "cutscene"
    assert kinds["overworld"] == "internal"
    assert sum(k == "race" for k in kinds.values()) >= 15


@pytest.mark.game
@pytest.mark.parametrize("mode", ["async", "vector_entry_point"])
def test_gymnasium_make_vec_runs_the_game(mode):
    result = probe("make_vec", mode=mode)
    assert result["error"] is None, result["error"]
    assert min(result["speeds"]) > 1.0, "both karts drive"


@pytest.mark.game
def test_forked_worker_of_a_game_process_fails_at_once():
    # Gymnasium's async mode forks; a parent that already ran a game cannot be forked into a
    # game worker: one clear error, no hang (the probe's timeout would catch a hang).
    result = probe("make_vec", mode="async", after_game=True, timeout=120)
    assert result["error"] is not None and "forked" in result["error"]
    assert "spawn" in result["error"]
    # The vector entry point spawns its workers: it works from the same parent.
    result = probe("make_vec", mode="vector_entry_point", after_game=True, timeout=300)
    assert result["error"] is None, result["error"]


@pytest.mark.game
def test_coach_laps_lighthouse_without_rendering():
    for drift in (True, False):
        result = probe("drive", render=False, steps=2000, drift=drift)
        assert result["finished"] and result["terminated"], result["steps"]
        # At difficulty 0 the coach laps in about 607 steps; 700 leaves room, a crash won't fit.
        assert 500 < result["steps"] < 700
        assert result["return"] == pytest.approx(sum(result["rewards"]), abs=1e-3)
        # A lap is worth about its length (880 m) minus one per step.
        assert result["return"] == pytest.approx(880 - result["steps"], abs=5)


@pytest.mark.game
def test_game_ai_laps_lighthouse():
    result = probe("drive", render=False, steps=2000, controller="ai", seed=0)
    assert result["finished"] and 500 < result["steps"] < 900


@pytest.mark.game
def test_reward_matches_plain_recomputation():
    result = probe("drive", render=False, steps=300, seed=3)
    np.testing.assert_allclose(result["rewards"], result["recomputed"], atol=1e-4)
    rewards = np.array(result["rewards"])
    assert (rewards[:40] == -1).all(), "no progress is paid during the countdown"
    assert rewards[100:].max() > 0, "progress must be paid once the kart drives"


@pytest.mark.game
def test_rendered_images_are_the_game_view_and_change():
    result = probe("drive", render=True, steps=120, seed=0)
    assert result["image_shape"] == [96, 128, 3] and result["image_dtype"] == "uint8"
    assert min(result["image_std_per_frame"]) > 10, "a frame is blank"
    change = np.array(result["image_change"])
    assert change[80:].mean() > 3 * max(change[5:30].mean(), 0.1), \
        "images must change more while the kart drives than during the countdown"
    # Rendering does not change the physics: same trajectory as without rendering.
    plain = probe("drive", render=False, steps=120, seed=0)
    np.testing.assert_allclose(result["positions"], plain["positions"], atol=1e-3)


@pytest.mark.game
def test_truncation_at_step_limit():
    result = probe("drive", render=False, steps=1000, max_steps=90)
    assert result["truncated"] and not result["terminated"] and result["steps"] == 90


@pytest.mark.game
def test_vector_env_runs_one_game_per_process():
    result = probe("vector_env", num_envs=2, steps=80)
    assert result["velocity_shape"] == [2, 3] and result["image_shape"] == [2, 96, 128, 3]
    assert min(result["speeds"][-1]) > 1.0, "both karts drive"


@pytest.mark.game
def test_error_unknown_track_lists_valid_ones():
    result = probe("make_env", render=False, track="no_such_track")
    assert "unknown track 'no_such_track'" in result["error"] and "lighthouse" in result["error"]


@pytest.mark.game
def test_error_missing_assets_says_how_to_install():
    result = probe("make_env", env={"JAXKART_STK_DATA": "/nonexistent"}, render=False)
    assert "assets not found" in result["error"]
    assert "apt-get install supertuxkart-data" in result["error"]


@pytest.mark.game
def test_error_no_xvfb(tmp_path):
    # A PATH with python but no Xvfb.
    (tmp_path / "bin").mkdir()
    result = probe("make_env", env={"PATH": str(tmp_path / "bin")}, render=True)
    assert "Xvfb not found" in result["error"] and "apt-get install xvfb" in result["error"]


@pytest.mark.game
def test_error_second_env_in_same_process():
    result = probe("second_env")
    assert result["error"] and "one race per process" in result["error"]
    assert "make_vector_env" in result["error"]


# --- The track's drive graph (jaxkart.env.TrackPath), on synthetic paths ---------------------


def square_loop(side: float = 40.0, step: float = 10.0, width: float = 11.3):
    """A plain loop like lighthouse: nodes `step` m long around a square, contiguous labels."""
    corners = np.array([[0, 0, 0], [side, 0, 0], [side, 0, side], [0, 0, side]], np.float64)
    per_side = int(side / step)
    points = [corners[c] + (corners[(c + 1) % 4] - corners[c]) * k / per_side
              for c in range(4) for k in range(per_side)]
    points.append(points[0])
    nodes = np.stack([np.stack([points[i], points[i + 1]]) for i in range(len(points) - 1)])
    labels = np.stack([np.arange(len(nodes)) * step, np.arange(1, len(nodes) + 1) * step], 1)
    return nodes, labels, np.full(len(nodes), width), 4 * side


ROUTE_END = 10.0 + 19.0 + 20.0 + float(np.hypot(3.0, 19.0))  # the route's last label, 68.2


def loop_with_a_route():
    """The square loop and, after it in index order as pystk2 lists them, a second route that
    leaves it beside node 0's end at x = 10, runs 20 m away behind a "wall" and joins node 3
    (x 30-40) at x = 33. Labelled as SuperTuxKart does (the longest path to each node): the
    route is 10-68.2, the loop from node 3 on starts at 68.2 (its labels jump after node 2), so
    the loop has no label 30-68.2 and the route's nodes hold them, as on black_forest."""
    nodes, labels, widths, length = square_loop()
    route = np.array([[10, 0, -1], [10, 0, -20], [30, 0, -20], [33, 0, -1]], np.float64)
    route_nodes = np.stack([route[:-1], route[1:]], 1)
    lengths = np.linalg.norm(route[1:] - route[:-1], axis=1)
    ends = 10.0 + np.cumsum(lengths)
    route_labels = np.stack([ends - lengths, ends], 1)
    shift = ROUTE_END - labels[3, 0]
    labels = labels.copy()
    labels[3:] += shift
    return (np.concatenate([nodes, route_nodes]), np.concatenate([labels, route_labels]),
            np.concatenate([widths, np.full(3, 6.0)]), length + shift)


def on_node(path, node: int, label: float) -> np.ndarray:
    frac = (label - path.d0[node]) / (path.d1[node] - path.d0[node])
    return path.starts[node] + frac * (path.ends[node] - path.starts[node])


def test_plain_loop_aim_point_is_the_label_point_bit_for_bit():
    # What keeps lighthouse's coach laps (and its collected data) unchanged: on a plain loop the
    # graph walk lands where the label lookup did, in the same floating-point operations.
    from jaxkart.env import AIM_LOOKAHEAD, TrackPath

    path = TrackPath(*square_loop())
    assert (path.successor == (np.arange(16) + 1) % 16).all() and not path.label_jump.any()
    for distance in np.linspace(0.0, 159.99, 1001):
        node = path.node_of(on_node(path, int(distance // 10), distance), distance)
        ahead = path.point_ahead(on_node(path, node, distance), distance, 15.0, node)
        np.testing.assert_array_equal(ahead, path.point_at(distance + 15.0))
        assert path.lookahead_at(node, distance) == AIM_LOOKAHEAD  # 11.3 m wide: 15 m


def test_aim_point_follows_the_kart_route_not_a_label_across_a_wall():
    from jaxkart.env import TrackPath

    path = TrackPath(*loop_with_a_route())
    assert path.successor[15] == 0 and path.successor[18] == 3  # the lap, the route's join
    # A kart on the loop at x = 25 (label 25): 5 m to node 2's end, then 10 m on node 3.
    kart = on_node(path, 2, 25.0)
    assert path.node_of(kart, 25.0) == 2
    np.testing.assert_allclose(path.point_ahead(kart, 25.0, 15.0), [40, 0, 0], atol=1e-9)
    # The label lookup (the old aim point) finds label 40 on the route, behind the wall.
    np.testing.assert_allclose(path.point_at(40.0), [21, 0, -20], atol=1e-9)
    # A kart on the route's last node at label 60: 8.2 m to its end at x = 33, then 6.8 m on.
    kart = on_node(path, 18, 60.0)
    assert path.node_of(kart, 60.0) == 18
    end = 33.0 + 15.0 - (ROUTE_END - 60.0)
    np.testing.assert_allclose(path.point_ahead(kart, 60.0, 15.0), [end, 0, 0], atol=1e-9)


def test_label_jump_at_a_join_keeps_the_distance_along_the_route():
    from jaxkart.env import TrackPath

    path = TrackPath(*loop_with_a_route())
    # The loop's labels jump by 38.2 after node 2; the route joins node 3 3 m after its start.
    assert path.label_jump[2] == pytest.approx(ROUTE_END - 30.0)
    assert path.label_jump[18] == pytest.approx(3.0)
    assert not np.delete(path.label_jump, [2, 18]).any()
    kart = on_node(path, 16, 12.0)  # 2 m down the route's first node: 15 m on, still on it
    np.testing.assert_allclose(path.point_ahead(kart, 12.0, 15.0), [10, 0, -18], atol=1e-9)


def test_node_of_keeps_the_kart_on_its_route_where_two_run_side_by_side():
    from jaxkart.env import TrackPath

    path = TrackPath(*loop_with_a_route())
    kart, label = np.array([11.0, 0.0, -0.5]), 10.5  # on both roads: loop node 1, route node 16
    assert path.node_of(kart, label) == 1  # nearest centre line
    assert path.node_of(kart, label, previous=16) == 16  # it was on the route: it stays
    assert path.node_of(kart, label, previous=0) == 1


def test_lookahead_shrinks_where_the_road_narrows():
    from jaxkart.env import AIM_WIDTHS, TrackPath

    nodes, labels, widths, length = square_loop()
    widths = widths.copy()
    widths[3] = 4.0  # 4 m wide from label 30 to 40
    path = TrackPath(nodes, labels, widths, length)
    assert path.lookahead_at(1, 16.0) == AIM_WIDTHS * 4.0  # node 3 starts 14 m ahead
    assert path.lookahead_at(1, 12.0) == 15.0  # 18 m ahead: not yet
    assert path.lookahead_at(4, 41.0) == 15.0  # past it


def test_recover_after_must_be_positive():
    from jaxkart.env import SuperTuxKartEnv

    with pytest.raises(ValueError, match="recover_after"):
        SuperTuxKartEnv(render=False, recover_after=0)


# --- Other tracks (the real game) ------------------------------------------------------------

COACH_LAPS = """
import json, sys
from jaxkart import actors, rollout
from jaxkart.env import SuperTuxKartEnv
out = {}
for drift in (False, True):
    env = SuperTuxKartEnv(track=sys.argv[1], render=False, max_steps=None)
    env.reset(seed=1234)
    env.max_steps = int(3 * env._track_info.length)  # the survey's limit
    record = rollout.run_episode(env, actors.CoachActor(drift=drift), seed=1234).record
    out["drift" if drift else "no_drift"] = {k: record[k] for k in ("steps", "finished", "rescues")}
    out["length"] = env._track_info.length
    env.close()
print("RESULT " + json.dumps(out))
"""


def run_code(code: str, *args: str, timeout: float = 300) -> dict:
    """Runs `code` (it prints one "RESULT <json>" line) in a fresh process."""
    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"failed:\n{proc.stdout}\n{proc.stderr}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.mark.game
@pytest.mark.parametrize("track", ["zengarden", "cocoa_temple", "stk_enterprise",
                                   "ravenbridge_mansion", "black_forest"])
def test_coach_laps_the_tracks_it_got_stuck_on(track):
    # Before the drive-graph walk and the narrow-road lookahead the coach never finished these
    # (63-223 stuck moments each): it aimed at another route's node across a wall, or cut a
    # narrow road's bends into its walls. The game AI laps them in 588-2034 steps.
    result = run_code(COACH_LAPS, track)
    for mode in ("no_drift", "drift"):
        lap = result[mode]
        assert lap["finished"], (mode, lap)
        assert lap["steps"] < 0.8 * result["length"], (mode, lap)  # about 0.7 steps a metre


@pytest.mark.game
def test_coach_lighthouse_laps_are_unchanged():
    # The collected lighthouse datasets were driven by this coach: the same laps, step for step
    # (608 without drift, 606 with, as before the aim point followed the drive graph).
    result = run_code(COACH_LAPS, "lighthouse")
    assert result["no_drift"] == {"steps": 608, "finished": True, "rescues": 0}
    assert result["drift"] == {"steps": 606, "finished": True, "rescues": 0}


INTO_A_WALL = """
import json, sys
import numpy as np
from jaxkart import actors
from jaxkart.env import SuperTuxKartEnv
recover_after = None if sys.argv[1] == "none" else int(sys.argv[1])
env = SuperTuxKartEnv(track="lighthouse", render=False, max_steps=400, recover_after=recover_after)
coach = actors.CoachActor(drift=False)
obs, info = env.reset(seed=1234)
coach.reset(1234)
moved_at_rescue, recovered, done = [], None, False
while not done:
    # The coach for 80 steps, then slightly left into the wall at about 141 m.
    action = (coach.act(obs, info) if info["steps"] < 80
              else {"steer": -0.3, "acceleration": 1.0, "drift": 0, "brake": 0})
    before, rescues, recoveries = np.array(obs["velocity"]), info["rescues"], info["recoveries"]
    location = np.array(env._state.karts[0].location)
    obs, reward, terminated, truncated, info = env.step(action)
    kart = env._state.karts[0]
    if info["rescues"] > rescues:
        moved_at_rescue.append(float(np.linalg.norm(np.array(kart.location) - location)))
    if info["recoveries"] > recoveries and recovered is None:
        path = env._track_info
        offset = path.segment_distances(kart.location)[0][env._path_node]
        recovered = {"step": info["steps"], "offset": float(offset),
                     "speed": float(np.linalg.norm(kart.velocity))}
    done = terminated or truncated
print("RESULT " + json.dumps({"distance": info["distance"], "rescues": info["rescues"],
                              "recoveries": info["recoveries"], "moved": moved_at_rescue,
                              "recovered": recovered}))
"""


@pytest.mark.game
def test_rescue_action_moves_nothing_and_recover_after_does():
    # pystk2 0.4.0 ignores a player's rescue action: the reference's rescue rule counts the
    # stuck kart but leaves it against the wall (progress stops near 141 m for 220 steps).
    stuck = run_code(INTO_A_WALL, "none")
    assert stuck["rescues"] >= 4 and stuck["recoveries"] == 0
    assert max(stuck["moved"]) < 0.5, stuck["moved"]
    assert stuck["distance"] < 150
    # recover_after=30 puts it back on the centre line, at rest (one step of acceleration
    # later: under 3 m/s), and it drives on.
    recovered = run_code(INTO_A_WALL, "30")
    assert recovered["recoveries"] >= 1 and recovered["distance"] > stuck["distance"] + 20
    assert recovered["recovered"]["offset"] < 1.0 and recovered["recovered"]["speed"] < 3.0
