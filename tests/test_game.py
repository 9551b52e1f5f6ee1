"""jaxkart.game: the assets link, the private Xvfb display, the once-per-process pystk2 init,
the graphics it sets up, its game-clock hook and its quiet start-up.

pystk2 initialises once per process, so each check that starts the game runs in a fresh
process (`run_in_game_process`); tests/test_env.py covers the errors seen through the
environment (missing assets, no Xvfb, a forked child, a second environment).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from jaxkart import game

ROOT = Path(__file__).resolve().parents[1]


def run_in_game_process(code: str, env: dict | None = None, timeout: float = 120) -> tuple[
        dict, subprocess.CompletedProcess]:
    """Runs `code` (which prints `RESULT <json>` last) in a fresh Python; (result, process)."""
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT,
                          env=dict(os.environ, **(env or {})), capture_output=True, text=True,
                          timeout=timeout)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("RESULT "):]), proc


def process_gone(pid: int) -> bool:
    """Whether `pid` has exited (a zombie counts as exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def x_screen_size(display: str) -> tuple[int, int]:
    """(width, height) of screen 0 of an X display, asked of the server through libX11."""
    x11 = ctypes.CDLL("libX11.so.6")
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = (ctypes.c_char_p,)
    x11.XDisplayWidth.argtypes = x11.XDisplayHeight.argtypes = (ctypes.c_void_p, ctypes.c_int)
    x11.XCloseDisplay.argtypes = (ctypes.c_void_p,)
    handle = x11.XOpenDisplay(display.encode())
    assert handle, f"cannot open X display {display}"
    try:
        return x11.XDisplayWidth(handle, 0), x11.XDisplayHeight(handle, 0)
    finally:
        x11.XCloseDisplay(handle)


# --- assets (no game) ------------------------------------------------------------------------------

def fake_assets(path: Path) -> Path:
    (path / "tracks").mkdir(parents=True)
    (path / "karts").mkdir()
    return path


def test_assets_dir_is_jaxkart_stk_data_or_debians(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXKART_STK_DATA", raising=False)
    assert game.assets_dir() == game.DEBIAN_ASSETS
    monkeypatch.setenv("JAXKART_STK_DATA", str(tmp_path))
    assert game.assets_dir() == tmp_path


def test_ensure_assets_links_pystk2s_cache_to_the_assets_so_it_downloads_nothing(
        monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cache = tmp_path / "cache" / "PySuperTuxKart2" / game.ASSETS_VERSION
    first = fake_assets(tmp_path / "first")
    monkeypatch.setenv("JAXKART_STK_DATA", str(first))
    assert game.ensure_assets() == first
    assert (cache / "data").is_symlink() and (cache / "data").resolve() == first.resolve()
    marker = cache / "__downloaded__.txt"  # pystk2 downloads unless this exists
    assert marker.is_file()
    marker.write_text("kept\n")
    game.ensure_assets()  # idempotent: the same link, the marker untouched
    assert (cache / "data").resolve() == first.resolve() and marker.read_text() == "kept\n"

    second = fake_assets(tmp_path / "second")  # other assets: the link follows them
    monkeypatch.setenv("JAXKART_STK_DATA", str(second))
    game.ensure_assets()
    assert (cache / "data").resolve() == second.resolve()
    (cache / "data").unlink()
    (cache / "data").symlink_to(tmp_path / "gone")  # a dangling link is replaced
    game.ensure_assets()
    assert (cache / "data").resolve() == second.resolve()


def test_ensure_assets_refuses_incomplete_assets_and_writes_nothing(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    partial = tmp_path / "partial"
    (partial / "tracks").mkdir(parents=True)  # no karts/
    monkeypatch.setenv("JAXKART_STK_DATA", str(partial))
    with pytest.raises(game.GameSetupError) as error:
        game.ensure_assets()
    assert str(partial) in str(error.value) and "apt-get install supertuxkart-data" in str(
        error.value)
    assert not (tmp_path / "cache").exists()


# --- which environment holds the race (no game) ----------------------------------------------------

class FakeEnv:
    def __init__(self):
        self.evictions = 0

    def _evicted(self):
        self.evictions += 1


def test_take_race_evicts_only_the_previous_owner(monkeypatch):
    monkeypatch.setattr(game.GAME, "owner", None)
    first, second = FakeEnv(), FakeEnv()
    game.take_race(first)
    game.take_race(first)  # a reset of the same environment evicts nothing
    assert first.evictions == 0 and game.GAME.owner is first
    game.take_race(second)
    assert first.evictions == 1 and second.evictions == 0 and game.GAME.owner is second
    game.release_game(first)  # not the owner: changes nothing
    assert game.GAME.owner is second
    game.release_game(second)
    assert game.GAME.owner is None
    game.take_race(first)  # after a release nobody is evicted
    assert first.evictions == 1 and second.evictions == 0


# --- the private X server ------------------------------------------------------------------------

XVFB = """
import json
from jaxkart import game
from test_game import process_gone, x_screen_size
display = game.XvfbDisplay(80, 60)
name = display.start()
size, pid = x_screen_size(name), display.process.pid
display.stop()
stopped = process_gone(pid) and display.process is None
display.stop()  # a second stop is harmless
print("RESULT " + json.dumps({"name": name, "number": display.number, "size": size,
                              "stopped": stopped}))
"""


@pytest.mark.game
def test_xvfb_display_has_the_image_size_and_stops():
    # In a fresh process: Popen with a preexec_fn forks, which JAX's threads here make unsafe.
    path = os.pathsep.join(filter(None, [str(Path(__file__).parent),
                                         os.environ.get("PYTHONPATH")]))
    result, _ = run_in_game_process(XVFB, env={"PYTHONPATH": path})
    assert result["name"] == f":{result['number']}" and result["size"] == [80, 60]
    assert result["stopped"]


@pytest.mark.game
def test_xvfb_dies_with_the_game_process_even_on_kill_9():
    code = ("from jaxkart import game; import time; d = game.XvfbDisplay(64, 48); "
            "print(d.start(), d.process.pid, flush=True); time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                              text=True)
    try:
        name, pid = parent.stdout.readline().split()
        xvfb = int(pid)
        assert not process_gone(xvfb) and x_screen_size(name) == (64, 48)
    finally:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 10
    while not process_gone(xvfb) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process_gone(xvfb), "Xvfb outlived the process that started it"


# --- the game, once per process ------------------------------------------------------------------

RENDERED = """
import json, os
import numpy as np
import pystk2
from jaxkart import game, game_clock
from jaxkart.env import SuperTuxKartEnv

inits = []
real_init = pystk2.init
pystk2.init = lambda config: (inits.append([config.screen_width, config.screen_height]),
                              real_init(config))[1]
env = SuperTuxKartEnv(render=True, image_shape=({h}, {w}, 3), max_steps=50)
obs, info = env.reset(seed=0)
calls_at_reset = game_clock.CLOCK.calls
for _ in range(10):
    obs, *_ = env.step({{"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0}})
calls = game_clock.CLOCK.calls - calls_at_reset
np.save({out!r}, obs["image"])
game.init_game(True, {w}, {h})  # again, the same: nothing happens
errors = []
for args in [(True, {w} * 2, {h} * 2), (False, {w}, {h})]:
    try:
        game.init_game(*args)
        errors.append(None)
    except game.GameSetupError as e:
        errors.append(str(e))
from OpenGL import GL
extensions = [GL.glGetStringi(GL.GL_EXTENSIONS, i).decode()
              for i in range(int(GL.glGetIntegerv(GL.GL_NUM_EXTENSIONS)))]
print("RESULT " + json.dumps({{
    "inits": inits, "errors": errors, "mode": game.GAME.mode, "pid_ok": game.GAME.pid == os.getpid(),
    "display": os.environ["DISPLAY"], "xvfb": [game.GAME.display.width, game.GAME.display.height],
    "clock_calls": calls, "clock_now": game_clock.now(), "installed": game_clock.CLOCK.installed,
    "extensions": len(extensions),
    "anisotropic_ext": "GL_EXT_texture_filter_anisotropic" in extensions,
    "shape": list(obs["image"].shape)}}))
"""


@pytest.fixture(scope="module")
def rendered_64x48(tmp_path_factory):
    """(result, process, last frame) of RENDERED at 64x48, in its own process."""
    out = tmp_path_factory.mktemp("rendered") / "frame.npy"
    result, proc = run_in_game_process(RENDERED.format(h=48, w=64, out=str(out)))
    return result, proc, np.load(out)


@pytest.mark.game
def test_rendering_init_is_once_per_process_at_the_asked_size(rendered_64x48):
    result, proc, _ = rendered_64x48
    assert result["inits"] == [[64, 48]]  # pystk2.init once, at the asked size
    assert result["mode"] == "render" and result["pid_ok"]
    # a second init with the same settings is a no-op; other settings are refused in one line
    same_size_render, no_render = result["errors"]
    assert "already runs the game with render=True at (64, 48)" in same_size_render
    assert "already runs the game with render=True" in no_render
    assert all("\n" not in e and "make_vector_env" in e for e in result["errors"])
    # the game draws on a private Xvfb screen exactly the frame's size
    assert result["xvfb"] == [64, 48] and result["display"].startswith(":")
    assert result["shape"] == [48, 64, 3]
    # Mesa's anisotropic filtering extension is hidden from the game (llvmpipe stalls with it)
    assert result["extensions"] > 50 and not result["anisotropic_ext"]
    # the scenery's clock is the virtual one, moved by the steps: 10 steps after the reset's
    # one countdown tick is 1.1 s, and the game read it while drawing them
    assert result["installed"] and result["clock_now"] == pytest.approx(1.1)
    assert result["clock_calls"] > 0
    # the process exits cleanly with its game and display (no Xlib "XIO" abort at exit)
    assert "XIO" not in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.game
def test_frames_at_another_size_are_the_whole_view_not_a_crop(rendered_64x48, tmp_path):
    result, _ = run_in_game_process(RENDERED.format(h=96, w=128, out=str(tmp_path / "big.npy")))
    assert result["xvfb"] == [128, 96]
    small = rendered_64x48[2].astype(np.float64)
    big = np.load(tmp_path / "big.npy").astype(np.float64)
    assert small.shape == (48, 64, 3) and big.shape == (96, 128, 3)
    assert small.std() > 10, "a blank frame"
    halved = big.reshape(48, 2, 64, 2, 3).mean(axis=(1, 3))

    def correlation(a, b):
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    # the same scene, drawn at half the size (measured: 0.94); a 64x48 crop of the big
    # frame, what a window larger than the frame would give, matches far worse (~0.3)
    assert correlation(small, halved) > 0.8
    for crop in (big[48:, :64], big[:48, :64], big[24:72, 32:96]):
        assert correlation(small, crop) < 0.6


QUIET = """
import json, sys
from jaxkart import game, game_clock
print("before", flush=True)
game.init_game(False, 128, 96)
game.init_game(False, 64, 48)  # without graphics the size is not a setting: no error
print("after", flush=True)
print("RESULT " + json.dumps({"mode": game.GAME.mode, "display": game.GAME.display is not None,
                              "installed": game_clock.CLOCK.installed}))
"""


@pytest.mark.game
def test_headless_init_is_quiet_needs_no_display_and_hooks_the_clock():
    result, proc = run_in_game_process(QUIET, env={"JAXKART_GAME_VERBOSE": ""})
    assert result["mode"] == "none" and not result["display"]
    assert result["installed"] and result["installed"].endswith(".so")
    # the game's start-up banner is kept off stdout and stderr; Python's own output is not
    assert proc.stdout.splitlines()[:2] == ["before", "after"]
    assert len(proc.stdout.splitlines()) == 3
    assert "Rendering Engine" not in proc.stderr
    # the control: with JAXKART_GAME_VERBOSE the banner shows, so the check above can fail
    _, verbose = run_in_game_process(QUIET, env={"JAXKART_GAME_VERBOSE": "1"})
    assert "Rendering Engine" in verbose.stdout + verbose.stderr


@pytest.mark.game
def test_wall_clock_mode_leaves_the_games_clock_alone():
    result, _ = run_in_game_process(QUIET, env={"JAXKART_WALL_CLOCK": "1"})
    assert result["mode"] == "none" and result["installed"] is None
