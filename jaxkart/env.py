"""SuperTuxKart (pystk2 0.4.0) as a Gymnasium environment: one kart, what the kart sees.

    env = gymnasium.make("jaxkart/SuperTuxKart-v0", track="lighthouse", laps=1)
    obs, info = env.reset(seed=1234)
    obs, reward, terminated, truncated, info = env.step(action)

Observation: {"image": uint8 [96, 128, 3] (the game's own frame after the step; zeros when
render=False), "velocity": float32 [3] (world frame), "rotation": float32 [4] (quaternion)}.
Action: {"steer": [-1, 1], "acceleration": [0, 1], "drift": {0, 1}, "brake": {0, 1}}.
Reward: -1 per step, plus every metre of new best progress along the track (paid once).

Aligned steps: the action passed to `step` is applied by the game in that step, and the
observation `step` returns is the state after it (the reference lagged by one tick).

`info` carries privileged state for controllers and bookkeeping, never part of the observation:
"aim" (the exact aim point (x, y) in [-1, 1] from the track's centre line), "speed",
"distance", "steps", "return", "rescues", "recoveries", "finished", "finish_time", and for the
game AI "ai_action" (the action the AI took this step).

The rescue a stuck kart gets by default is the reference's (the game's rescue action after 30 slow
steps), and in pystk2 0.4.0 that action does nothing for a player's kart (its controller ignores
it): `rescues` counts stuck moments, a kart against a wall stays there. `recover_after=N` (off by
default) puts a kart that made less than a metre of progress in N steps back on the track.
"""

from __future__ import annotations

import functools
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from jaxkart import game, game_clock

IMAGE_SHAPE = (96, 128, 3)
STEP_SIZE = 0.1  # seconds of game time per step (pystk2's default RaceConfig.step_size)
ENV_ID = "jaxkart/SuperTuxKart-v0"
FLAT_ENV_ID = "jaxkart/SuperTuxKart-flat-v0"  # one Box action (see FlatActionSuperTuxKartEnv)
RESCUE_SPEED = 1.0  # m/s: slower than this ...
RESCUE_INTERVAL = 30  # ... more than this many steps after the last rescue (or the start)
RECOVERY_LIFT = 0.5  # m above the centre line where a recovered kart is put down
RECOVERY_PROGRESS = 1.0  # m of new progress that count as progress for `recover_after`
AIM_LOOKAHEAD = 15.0  # metres along the centre line
AIM_ANGLE_SCALE = math.radians(45.0)  # angle that maps to aim x = +-1
AIM_WIDTHS = 2.0  # the aim point is at most this many road widths ahead (narrow roads)

def list_tracks() -> list[str]:
    """Every track the installed game has, read from its assets (no game is started).

    The same list as `pystk2.list_tracks()` (a test checks it): the directories of the assets'
    `tracks/` that hold a `track.xml`.
    """
    tracks = game.assets_dir() / "tracks"
    if not tracks.is_dir():
        game.ensure_assets()  # raises the clear "assets not found ... install" error
    return sorted(p.parent.name for p in tracks.glob("*/track.xml"))


def track_kinds() -> dict[str, str]:
    """Each track's kind from the game's own track data (`track.xml`): "race", "arena",
    "soccer", "cutscene" or "internal" (the overworld, the tutorial): SuperTuxKart's own tests
    (`Track::isArena`, `isSoccer`, `isCutscene`, `isInternal`)."""
    import xml.etree.ElementTree as ET

    kinds = {}
    for name in list_tracks():
        attrs = ET.parse(game.assets_dir() / "tracks" / name / "track.xml").getroot().attrib
        flag = {k: attrs.get(k, "N").strip().upper() in ("Y", "YES", "TRUE", "1")
                for k in ("cutscene", "internal", "soccer", "arena")}
        kinds[name] = next((k for k, on in flag.items() if on), "race")
    return kinds


def race_tracks() -> list[str]:
    """The tracks a race can be driven on: not arenas, soccer fields, cutscenes or internal."""
    return [name for name, kind in track_kinds().items() if kind == "race"]


def observation_space(image_shape=IMAGE_SHAPE) -> spaces.Dict:
    return spaces.Dict({
        "image": spaces.Box(0, 255, image_shape, np.uint8),
        "velocity": spaces.Box(-1e3, 1e3, (3,), np.float32),
        "rotation": spaces.Box(-1.0, 1.0, (4,), np.float32),
    })


def action_space() -> spaces.Dict:
    return spaces.Dict({
        "steer": spaces.Box(-1.0, 1.0, (), np.float32),
        "acceleration": spaces.Box(0.0, 1.0, (), np.float32),
        "drift": spaces.Discrete(2),
        "brake": spaces.Discrete(2),
    })


class SuperTuxKartEnv(gym.Env):
    """One race of one kart. See the module docstring for spaces, reward and info.

    Args:
      track: any track of `list_tracks()`.
      laps: laps to finish (terminated when the game says the kart finished them).
      render: draw and return images (needs Xvfb + Mesa); False runs the game without
        graphics, thousands of steps per second, with zero images.
      max_steps: truncate after this many steps (None: never).
      controller: "agent" (actions come from `step`) or "ai" (the game's AI drives; the
        action passed to `step` is ignored and the AI's is returned in info["ai_action"]).
      difficulty: the race difficulty (0-2). It sets the AI's level (0: no items) AND the top
        speed of every kart, the player's too (lighthouse coach: 609 steps at 0, 427 at 2), so
        compare controllers at one difficulty only.
      kart: kart model name (None: the game's default).
      rescue: rescue a stuck kart (speed < 1 m/s for more than 30 steps after the start or the
        last rescue), as the reference environment did; the agent never rescues itself. The
        game AI (controller="ai") rescues itself, so this applies to "agent" only. pystk2 0.4.0
        ignores the rescue action of a player's kart, so this counts stuck moments (`rescues`)
        and moves nothing.
      recover_after: None (the default, the reference's protocol) or a number of steps: a kart
        that made less than a metre of new progress down the track in more than that many
        steps after the countdown (or its last recovery) is put back on the centre line of its
        route where it is, facing down the track, at rest (info["recoveries"]). "agent" only.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, track: str = "lighthouse", laps: int = 1, render: bool = True,
                 max_steps: int | None = 1500, controller: str = "agent", difficulty: int = 0,
                 kart: str | None = None, rescue: bool = True, render_mode: str | None = None,
                 image_shape: tuple[int, int, int] = IMAGE_SHAPE,
                 recover_after: int | None = None):
        if controller not in ("agent", "ai"):
            raise ValueError(f"controller must be 'agent' or 'ai', not {controller!r}")
        if laps < 1:
            raise ValueError(f"laps must be >= 1, not {laps}")
        self.track, self.laps, self.render_images = track, int(laps), bool(render)
        self.max_steps, self.controller, self.difficulty = max_steps, controller, difficulty
        self.kart, self.rescue, self.render_mode = kart, rescue, render_mode
        if recover_after is not None and recover_after < 1:
            raise ValueError(f"recover_after must be None or >= 1, not {recover_after}")
        self.recover_after = recover_after
        self.image_shape = tuple(image_shape)
        self.observation_space = observation_space(self.image_shape)
        self.action_space = action_space()
        self._race = None
        self._closed = False
        self._evicted_error = None
        tracks = list_tracks()
        if track not in tracks:
            raise ValueError(f"unknown track {track!r}; valid tracks: {', '.join(tracks)}")
        # The game starts at the first reset, not here: building an environment to read its
        # spaces (Gymnasium's vector envs build one in the parent process) starts nothing.
        self._pystk2 = None
        self._state = None
        self._track_info = None
        self._last_image = np.zeros(self.image_shape, np.uint8)

    def _start_game(self) -> None:
        game.init_game(self.render_images, self.image_shape[1], self.image_shape[0])
        import pystk2

        self._pystk2 = pystk2
        self._state = pystk2.WorldState()

    # --- Gymnasium API -------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._closed:
            raise RuntimeError("reset() on a closed environment")
        if self._pystk2 is None:
            self._start_game()
        pystk2 = self._pystk2
        race_seed = int(self.np_random.integers(0, 2**31 - 1)) if seed is None else int(seed)
        self._stop_race()
        game.take_race(self)
        self._evicted_error = None
        config = pystk2.RaceConfig(track=self.track, laps=self.laps, num_kart=1, seed=race_seed,
                                   difficulty=self.difficulty, step_size=STEP_SIZE)
        player = config.players[0]
        player.controller = (pystk2.PlayerConfig.Controller.AI_CONTROL if self.controller == "ai"
                             else pystk2.PlayerConfig.Controller.PLAYER_CONTROL)
        if self.kart is not None:
            player.kart = self.kart
        game_clock.start_race(race_seed)  # the same seed: the same race, frames included
        self._race = pystk2.Race(config)
        self._race.start()
        # One tick of the countdown (the kart cannot move yet) so o_0 is a game frame, not the
        # loading screen.
        game_clock.advance(STEP_SIZE)
        self._race.step() if self.controller == "ai" else self._race.step(pystk2.Action())
        if self._track_info is None:
            self._track_info = TrackPath.from_game(pystk2)
        self._state.update()
        self._steps = 0
        self._return = 0.0
        self._best_progress = 0.0
        self._rescues = 0
        self._moving_since = None  # step at which the kart could first move (after countdown)
        self._last_rescue = None
        self._recoveries = 0
        self._last_gain = None  # step of the last metre of progress, recovery or countdown's end
        self._gain_mark = 0.0  # the best progress at _last_gain
        self._finished = False
        self._path_node = None  # the drive-graph node the kart was last on (TrackPath.node_of)
        self._race_seed = race_seed
        obs = self._observation(read_image=True)
        return obs, self._info()

    def step(self, action):
        if self._evicted_error is not None:
            raise game.GameSetupError(self._evicted_error)
        if self._race is None:
            raise RuntimeError("step() before reset()")
        kart = self._state.karts[0]
        game_clock.advance(STEP_SIZE)  # the scenery's animations move with the game's steps
        if self.controller == "ai":
            # The game's AI rescues itself when it is stuck (SkiddingAI); a race without a
            # player-controlled kart takes no action from us, not even a rescue (pystk2:
            # "Expected 0 actions, got 1").
            self._race.step()
            taken = self._race.get_kart_action(0)
            ai_action = _action_dict(taken)
        else:
            if self._should_recover():
                self._recover(kart)
            self._race.step(self._to_pystk_action(action, self._should_rescue(kart)))
            ai_action = None
        self._steps += 1
        self._state.update()
        kart = self._state.karts[0]
        if self._moving_since is None and self.can_move():
            self._moving_since = self._last_gain = self._steps
        progress = max(float(kart.overall_distance), 0.0) if kart.finished_laps >= 0 else 0.0
        # At the finish the game sometimes reports one lap more (a jump of ~880 m on lighthouse
        # in 1 of 150 collected laps) or a little over the length: progress ends at the finish.
        progress = min(progress, self.laps * self._track_info.length)
        reward = -1.0
        if progress > self._best_progress:
            reward += progress - self._best_progress
            self._best_progress = progress
        gained = self._best_progress - self._gain_mark
        if self._last_gain is not None and gained >= RECOVERY_PROGRESS:
            self._last_gain, self._gain_mark = self._steps, self._best_progress
        self._return += reward
        self._finished = bool(kart.has_finished_race) or kart.finished_laps >= self.laps
        terminated = self._finished
        truncated = (not terminated and self.max_steps is not None
                     and self._steps >= self.max_steps)
        obs = self._observation(read_image=True)
        info = self._info()
        if ai_action is not None:
            info["ai_action"] = ai_action
        return obs, float(reward), terminated, bool(truncated), info

    def render(self):
        if self.render_mode == "rgb_array":
            return self._last_image.copy()
        return None

    def close(self):
        if not self._closed:
            self._stop_race()
            game.release_game(self)
            self._closed = True

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # --- internals ---------------------------------------------------------------------

    def _evicted(self):
        self._stop_race()
        self._evicted_error = (
            "a second SuperTuxKart environment started a race in this process and stopped this "
            "one's (pystk2 runs one race per process): use one environment per process, e.g. "
            "jaxkart.env.make_vector_env(num_envs, ...)")

    def _stop_race(self):
        if self._race is not None:
            self._race.stop()
            self._race = None

    def can_move(self) -> bool:
        """Whether the race's countdown is over (the kart can move), after the last step."""
        if self._state is None:
            return False
        phase = self._state.phase
        phases = self._pystk2.WorldState.Phase
        return phase in (phases.GO_PHASE, phases.MUSIC_PHASE, phases.RACE_PHASE)

    def _should_rescue(self, kart) -> bool:
        if not self.rescue or self._moving_since is None:
            return False  # never during the countdown: the kart cannot move yet
        last = self._last_rescue if self._last_rescue is not None else self._moving_since
        if self._steps - last > RESCUE_INTERVAL and np.linalg.norm(kart.velocity) < RESCUE_SPEED:
            self._last_rescue = self._steps
            self._rescues += 1
            return True
        return False

    def _should_recover(self) -> bool:
        return (self.recover_after is not None and self._last_gain is not None
                and self._steps - self._last_gain > self.recover_after)

    def _recover(self, kart) -> None:
        """Puts the kart on its route's centre line at its distance, facing down the track."""
        position, heading = self._track_info.pose_at(self._path_node,
                                                     float(kart.distance_down_track))
        yaw = math.atan2(heading[0], heading[2])  # STK's forward is +Z; the quaternion is xyzw
        self._pystk2.WorldState.set_kart_location(
            0, [float(position[0]), float(position[1]) + RECOVERY_LIFT, float(position[2])],
            [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)], 0.0)
        self._recoveries += 1
        self._last_gain = self._steps

    def _to_pystk_action(self, action, rescue: bool):
        action = action or {}
        steer = float(np.clip(np.asarray(action.get("steer", 0.0)), -1.0, 1.0))
        accel = float(np.clip(np.asarray(action.get("acceleration", 0.0)), 0.0, 1.0))
        return self._pystk2.Action(steer=steer, acceleration=accel,
                                   drift=bool(int(np.asarray(action.get("drift", 0)))),
                                   brake=bool(int(np.asarray(action.get("brake", 0)))),
                                   rescue=rescue)

    def _observation(self, read_image: bool) -> dict:
        kart = self._state.karts[0]
        if self.render_images and read_image:
            self._last_image = read_frame(self.image_shape)
        return {
            "image": self._last_image.copy(),
            "velocity": np.array(kart.velocity, np.float32),
            "rotation": np.clip(np.array(kart.rotation, np.float32), -1.0, 1.0),
        }

    def _info(self) -> dict:
        kart = self._state.karts[0]
        path = self._track_info
        self._path_node = path.node_of(kart.location, float(kart.distance_down_track),
                                       self._path_node)
        return {
            "aim": path.aim_point(kart, node=self._path_node),
            "speed": float(np.linalg.norm(kart.velocity)),
            "distance": float(self._best_progress),
            "steps": self._steps,
            "return": float(self._return),
            "rescues": self._rescues,
            "recoveries": self._recoveries,
            "finished": self._finished,
            "finish_time": float(kart.finish_time) if self._finished else None,
            "race_seed": self._race_seed,
            "can_move": self._moving_since is not None,
        }


def read_frame(image_shape=IMAGE_SHAPE) -> np.ndarray:
    """The frame the game just drew (back buffer), uint8 [H, W, 3], top row first."""
    from OpenGL import GL

    height, width = image_shape[0], image_shape[1]
    clear_gl_errors(GL)
    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
    data = GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
    return np.frombuffer(data, np.uint8).reshape(height, width, 3)[::-1].copy()


def clear_gl_errors(GL, limit: int = 32) -> int:
    """Takes the GL errors left pending by the game's own drawing; returns how many there were.

    PyOpenGL checks glGetError after each of its calls, and GL keeps an error until someone asks
    for it, so an error the game's renderer left behind is reported by our next call (seen once
    in CI: GL_INVALID_OPERATION raised by glPixelStorei(GL_PACK_ALIGNMENT, 1), a call that
    cannot raise it). The game drew its frame anyway; our own calls stay checked after this.
    """
    count = 0
    while count < limit and GL.glGetError() != GL.GL_NO_ERROR:
        count += 1
    return count


def _action_dict(action) -> dict:
    return {"steer": float(action.steer), "acceleration": float(action.acceleration),
            "drift": int(bool(action.drift)), "brake": int(bool(action.brake))}


LABEL_TOLERANCE = 0.01  # m: node distances closer than this are continuous (no label jump)
JOIN_TOLERANCE = 1e-3  # m: a node starts where another ends (the same quad edge)
ROAD_MARGIN = 1.0  # m beyond half the path's width that still counts as on that road
ROUTE_MEMORY = 30.0  # m of its route ahead of the kart's last node that it is taken to be on


class TrackPath:
    """The track's drive graph, for the exact aim point (no learned model needed).

    pystk2 (0.4.0) gives one segment per node of the game's drive graph: from the centre of the
    node's entry edge to the centre of its exit edge, labelled with the node's distance from the
    start (SuperTuxKart labels each node with its longest path from the start line), but no
    successor lists. The main loop comes first in index order; a track with alternative routes
    (black_forest, cocoa_temple, ravenbridge_mansion, stk_enterprise) lists each route after it
    as a chain of nodes that leaves the loop beside one node and ends inside a later one, and
    its distance labels overlap the loop's. So a point "15 m down the track" is not found by its
    label alone (a label can belong to a node of another route, tens of metres away across a
    wall): it is found by walking the graph from the node the kart is on.

    The successors are rebuilt from positions: a node's successor is the node that starts where
    it ends; the last node of a route joins the nearest node ahead of it. Where a route's label
    jumps (it joins a longer route, or the loop at the finish line), the walk carries the jump.
    On a plain loop (lighthouse) nothing jumps and the point is the same, bit for bit, as the
    label's (`point_at`).

    Args: nodes [N, 2, 3] segment start/end points, distances [N, 2] their labels, widths [N]
    the path's width there, length: the lap's length (m).
    """

    def __init__(self, nodes, distances, widths, length: float):
        nodes = np.asarray(nodes, np.float64)
        distances = np.asarray(distances, np.float64)
        self.length = float(length)
        self.starts, self.ends = nodes[:, 0], nodes[:, 1]
        self.d0, self.d1 = distances[:, 0], distances[:, 1]
        self.widths = np.asarray(widths, np.float64).reshape(-1)
        self.successor, self.label_jump = self._link()

    @classmethod
    def from_game(cls, pystk2) -> TrackPath:
        """The path of the race the game is running now."""
        track = pystk2.Track()
        track.update()
        return cls(track.path_nodes, track.path_distance, track.path_width, track.length)

    def _wrap(self, jump: float) -> float:
        """A label difference brought into (-length/2, length/2]; continuous ones are 0."""
        jump = (jump + self.length / 2) % self.length - self.length / 2
        return 0.0 if abs(jump) < LABEL_TOLERANCE else float(jump)

    def _link(self) -> tuple[np.ndarray, np.ndarray]:
        count = len(self.d0)
        successor = np.full(count, -1, np.int64)
        label_jump = np.zeros(count)
        for i in range(count):
            gaps = np.linalg.norm(self.starts - self.ends[i], axis=1)
            touching = np.nonzero(gaps < JOIN_TOLERANCE)[0]
            if len(touching):
                j = (i + 1) % count if (i + 1) % count in touching else int(touching[0])
                successor[i], label_jump[i] = j, self._wrap(self.d0[j] - self.d1[i])
                continue
            # The last node of a route: it ends inside a node ahead of it (by label).
            distance, fraction = self.segment_distances(self.ends[i])
            ahead = (self.d1 - self.d1[i]) % self.length
            ahead[i] = self.length
            candidates = np.nonzero((ahead > 0) & (ahead < self.length / 2))[0]
            if not len(candidates):
                continue
            j = int(candidates[np.argmin(distance[candidates])])
            entry = self.d0[j] + fraction[j] * (self.d1[j] - self.d0[j])
            successor[i], label_jump[i] = j, self._wrap(entry - self.d1[i])
        return successor, label_jump

    def segment_distances(self, point) -> tuple[np.ndarray, np.ndarray]:
        """Distance from `point` to every node's segment [N], and where along it (0-1) [N]."""
        point = np.asarray(point, np.float64)
        along = self.ends - self.starts
        squared = np.maximum((along * along).sum(axis=1), 1e-12)
        fraction = np.clip(((point - self.starts) * along).sum(axis=1) / squared, 0.0, 1.0)
        nearest = self.starts + fraction[:, None] * along
        return np.linalg.norm(nearest - point, axis=1), fraction

    def node_of(self, location, distance: float, previous: int | None = None) -> int:
        """The node the kart is on, from its `location` and `distance` down the track.

        Of the nodes whose labels hold `distance`, those whose road holds the kart (within half
        the path's width, plus ROAD_MARGIN); of these, the ones on the route of the node it was
        on before (`previous` and the nodes ROUTE_MEMORY metres after it), so the kart stays on
        its route where two run side by side; then the nearest. None held: the nearest node.
        """
        d = distance % self.length
        tol = LABEL_TOLERANCE
        holding = np.nonzero((self.d0 - tol <= d) & (d <= self.d1 + tol))[0]
        if len(holding) == 1:
            return int(holding[0])
        if not len(holding):
            holding = np.arange(len(self.d0))
        offset = self.segment_distances(location)[0][holding]
        on_road = offset <= self.widths[holding] / 2 + ROAD_MARGIN
        pool = on_road.copy()
        if previous is not None:
            route = self.route_from(previous, ROUTE_MEMORY)
            pool &= np.isin(holding, route)
            if not pool.any():
                pool = on_road
        if not pool.any():
            pool = np.ones(len(holding), bool)
        return int(holding[pool][np.argmin(offset[pool])])

    def route_from(self, node: int, metres: float) -> list[int]:
        """`node` and the nodes after it along its successors, `metres` of path at least."""
        route, walked = [int(node)], 0.0
        while walked < metres and len(route) <= len(self.d0):
            walked += self.d1[route[-1]] - self.d0[route[-1]]
            following = int(self.successor[route[-1]])
            if following < 0:
                break
            route.append(following)
        return route

    def pose_at(self, node: int, distance: float) -> tuple[np.ndarray, np.ndarray]:
        """The centre-line point of `node` at `distance` (clamped to the node) and the node's
        direction (unit, [3])."""
        label = min(max(distance % self.length, self.d0[node]), self.d1[node])
        direction = self.ends[node] - self.starts[node]
        return self._point_on(node, label), direction / max(np.linalg.norm(direction), 1e-9)

    def point_at(self, distance: float) -> np.ndarray:
        """The point of the first node (by index) whose label holds `distance` (wraps around):
        the point down the track on a plain loop, not on a track with alternative routes."""
        d = distance % self.length
        inside = np.nonzero((self.d0 <= d) & (d <= self.d1))[0]
        i = int(inside[0]) if len(inside) else int(np.argmin(np.abs(self.d0 - d)))
        return self._point_on(i, d)

    def _point_on(self, i: int, label: float) -> np.ndarray:
        span = max(self.d1[i] - self.d0[i], 1e-6)
        frac = float(np.clip((label - self.d0[i]) / span, 0.0, 1.0))
        return self.starts[i] + frac * (self.ends[i] - self.starts[i])

    def point_ahead(self, location, distance: float, lookahead: float,
                    node: int | None = None) -> np.ndarray:
        """The centre-line point `lookahead` metres down the kart's own route, from the node it
        is on (`node`, default `node_of(location, distance)`), following each node's successor."""
        node = self.node_of(location, distance) if node is None else int(node)
        jump, jumped = 0.0, False
        for _ in range(len(self.d0) + 1):
            label = (distance + lookahead + jump) % self.length
            if jumped and self._wrap(label - self.d0[node]) < 0:
                return self.starts[node].copy()  # the point lies in the gap before a join
            if self.d0[node] <= label <= self.d1[node]:
                return self._point_on(node, label)
            if self.successor[node] < 0:
                break
            jumped = self.label_jump[node] != 0.0
            jump += self.label_jump[node]
            node = int(self.successor[node])
        return self.point_at(distance + lookahead)

    def lookahead_at(self, node: int, distance: float,
                     lookahead: float = AIM_LOOKAHEAD) -> float:
        """How far ahead to aim from `node` at `distance`: `lookahead`, or AIM_WIDTHS times the
        narrowest path width within `lookahead` metres down the route where that is less.

        A 15 m chord cuts the inside of a bend by up to a few metres, more than half the width of
        a narrow road: the coach then ran into the side and got stuck (zengarden, 6 m wide at
        its raised section; stk_enterprise, 2-4 m in its corridors). Factors 1.75-2.25 lap every
        race track. Lighthouse is 11.3 m wide everywhere, so its lookahead stays 15 m.
        """
        narrowest, walked = self.widths[node], self.d1[node] - distance % self.length
        for _ in range(len(self.d0)):
            if walked > lookahead or self.successor[node] < 0:
                break
            node = int(self.successor[node])
            narrowest = min(narrowest, self.widths[node])
            walked += self.d1[node] - self.d0[node]
        return min(lookahead, AIM_WIDTHS * float(narrowest))

    def aim_point(self, kart, lookahead: float = AIM_LOOKAHEAD,
                  node: int | None = None) -> np.ndarray:
        """(x, y) in [-1, 1]: angles to the point `lookahead` m ahead in the kart's frame, down
        the route of `node` (the node the kart is on; default: `node_of` its location).

        x is the horizontal angle (positive: to the right) and y the vertical angle, both
        divided by 45 degrees; the reference's coach heuristic reads x.
        """
        location = np.asarray(kart.location, np.float64)
        forward = np.asarray(kart.front, np.float64) - location
        distance = float(kart.distance_down_track)
        node = self.node_of(location, distance) if node is None else int(node)
        lookahead = self.lookahead_at(node, distance, lookahead)
        target = self.point_ahead(location, distance, lookahead, node) - location
        f = np.array([forward[0], 0.0, forward[2]])
        norm = np.linalg.norm(f)
        if norm < 1e-6:
            return np.zeros(2, np.float32)
        f /= norm
        right = np.array([f[2], 0.0, -f[0]])  # STK is left-handed: X right, Y up, Z forward
        ahead, side = float(target @ f), float(target @ right)
        flat = math.hypot(ahead, side)
        aim_x = math.atan2(side, ahead) / AIM_ANGLE_SCALE
        aim_y = math.atan2(float(target[1]), max(flat, 1e-6)) / AIM_ANGLE_SCALE
        return np.clip(np.array([aim_x, aim_y], np.float32), -1.0, 1.0)


class FlatActionSuperTuxKartEnv(SuperTuxKartEnv):
    """The same environment with one Box action, for libraries that want a flat action vector
    (Stable-Baselines3 and the like): float32 [4] = (steer in [-1, 1], acceleration in [0, 1],
    drift, brake), drift and brake on above 0.5. Registered as "jaxkart/SuperTuxKart-flat-v0".
    The observation is the same Dict (SB3's MultiInputPolicy takes it)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.action_space = flat_action_space()

    def step(self, action):
        return super().step(unflatten_action(action))


def flat_action_space() -> spaces.Box:
    return spaces.Box(np.array([-1, 0, 0, 0], np.float32), np.ones(4, np.float32), (4,),
                      np.float32)


def unflatten_action(action) -> dict:
    """float [4] (steer, acceleration, drift, brake) -> the environment's action dict."""
    a = np.asarray(action, np.float32).reshape(-1)
    if a.shape != (4,):
        raise ValueError(f"a flat action has 4 values (steer, acceleration, drift, brake), "
                         f"not shape {np.shape(action)}")
    return {"steer": float(a[0]), "acceleration": float(a[1]), "drift": int(a[2] > 0.5),
            "brake": int(a[3] > 0.5)}


def make_vector_env(num_envs: int, *, flat_actions: bool = False,
                    **env_kwargs) -> gym.vector.AsyncVectorEnv:
    """`num_envs` environments, each in its own process (pystk2 runs one race per process).

    The workers are spawned, not forked, so this works from a process that already runs a game.
    Also what `gymnasium.make_vec(ENV_ID, num_envs=N)` returns (the registered vector entry
    point).
    """
    env_id = FLAT_ENV_ID if flat_actions else ENV_ID
    return gym.vector.AsyncVectorEnv(
        [functools.partial(_make_registered, env_id, **env_kwargs) for _ in range(num_envs)],
        context="spawn")


def _make_flat_vector_env(num_envs: int, **env_kwargs) -> gym.vector.AsyncVectorEnv:
    return make_vector_env(num_envs, flat_actions=True, **env_kwargs)


def _make_registered(env_id: str = ENV_ID, **env_kwargs) -> gym.Env:
    register()  # in a spawned worker process nothing has registered the id yet
    return gym.make(env_id, **env_kwargs)


def register() -> None:
    """Registers ENV_ID and FLAT_ENV_ID (done on `import jaxkart`)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="jaxkart.env:SuperTuxKartEnv",
                     vector_entry_point="jaxkart.env:make_vector_env",
                     disable_env_checker=False)
    if FLAT_ENV_ID not in gym.registry:
        gym.register(id=FLAT_ENV_ID, entry_point="jaxkart.env:FlatActionSuperTuxKartEnv",
                     vector_entry_point="jaxkart.env:_make_flat_vector_env",
                     disable_env_checker=False)
