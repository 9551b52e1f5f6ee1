"""The game process's one-time set-up: assets, the headless X display, the renderer, pystk2.init.

pystk2 allows one `init` per process and one race at a time, so everything here is per process:
the first environment of a process initialises the game (with or without graphics) and later
environments of the same process reuse it, one at a time.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from jaxkart import determinism, game_clock

DEBIAN_ASSETS = Path("/usr/share/games/supertuxkart/data")
ASSETS_VERSION = "1.4"  # pysupertuxkart2 0.4.0 is built on SuperTuxKart 1.4
INSTALL_HINT = ("install them with: sudo apt-get install supertuxkart-data "
                "(Debian 12: version 1.4+dfsg-2), or run scripts/setup.sh")


class GameSetupError(RuntimeError):
    """The game cannot start here; the message says what to do."""


def assets_dir() -> Path:
    """The SuperTuxKart data directory: $JAXKART_STK_DATA or Debian's supertuxkart-data."""
    return Path(os.environ.get("JAXKART_STK_DATA", DEBIAN_ASSETS))


def ensure_assets() -> Path:
    """Points pystk2 at the installed 1.4 assets so it never tries to download them.

    pystk2 0.4.0 looks in <user cache>/PySuperTuxKart2/1.4 and downloads the game's sources
    from the internet unless `__downloaded__.txt` is there; we link its `data` to the assets.
    """
    data = assets_dir()
    if not (data / "tracks").is_dir() or not (data / "karts").is_dir():
        raise GameSetupError(f"SuperTuxKart assets not found in {data}; {INSTALL_HINT}")
    import platformdirs

    cache = Path(platformdirs.user_cache_dir("PySuperTuxKart2", "bpiwowar")) / ASSETS_VERSION
    cache.mkdir(parents=True, exist_ok=True)
    link = cache / "data"
    if link.is_symlink() and Path(os.readlink(link)) != data:
        link.unlink()
    if not link.exists():
        if link.is_symlink():
            link.unlink()  # dangling
        link.symlink_to(data)
    marker = cache / "__downloaded__.txt"
    if not marker.exists():
        marker.write_text(f"assets linked from {data} by jaxkart\n")
    return data


class XvfbDisplay:
    """A private Xvfb server whose screen is exactly the image size (the game window fills it)."""

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self.process: subprocess.Popen | None = None
        self.number: int | None = None

    def start(self) -> str:
        xvfb = shutil.which("Xvfb")
        if xvfb is None:
            raise GameSetupError(
                "Xvfb not found: rendering needs a virtual X server; install it with "
                "sudo apt-get install xvfb libgl1-mesa-dri, or run scripts/setup.sh "
                "(or pass render=False)")
        # -displayfd lets Xvfb pick a free display number and tell us when it is ready.
        read_fd, write_fd = os.pipe()
        command = [xvfb, "-displayfd", str(write_fd), "-screen", "0",
                   f"{self.width}x{self.height}x24", "-nolisten", "tcp", "-noreset"]
        # Xvfb dies with this process, even by kill -9 (PR_SET_PDEATHSIG). util-linux's setpriv
        # sets it after the exec, so no Python runs in the child: a preexec_fn would force a
        # plain fork, unsafe beside JAX's threads (a learner's worker starts its game there).
        setpriv = shutil.which("setpriv")
        extra = {} if setpriv else {"preexec_fn": _die_with_parent}
        if setpriv:
            command = [setpriv, "--pdeathsig", "TERM", *command]
        self.process = subprocess.Popen(
            command, pass_fds=(write_fd,), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True, **extra)
        os.close(write_fd)
        deadline = time.monotonic() + 20
        buf = b""
        with os.fdopen(read_fd, "rb") as pipe:
            while not buf.endswith(b"\n") and time.monotonic() < deadline:
                chunk = pipe.read(1)
                if not chunk:
                    break
                buf += chunk
        if not buf.strip().isdigit():
            self.stop()
            raise GameSetupError("Xvfb did not start (no display number reported)")
        self.number = int(buf)
        return f":{self.number}"

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            try:
                os.killpg(self.process.pid, signal.SIGTERM)
                self.process.wait(timeout=5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                self.process.kill()
        self.process = None


def _die_with_parent() -> None:
    """In the Xvfb child: terminate when the game process dies, even by kill -9."""
    try:
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class _GameProcess:
    """State of pystk2 in this process: initialised at most once, with or without graphics."""

    def __init__(self):
        self.mode: str | None = None  # "render" or "none"
        self.image_size: tuple[int, int] | None = None
        self.display: XvfbDisplay | None = None
        self.owner: object | None = None  # the environment holding the race now
        self.pid: int | None = None  # the process that initialised the game


GAME = _GameProcess()


def init_game(render: bool, width: int, height: int) -> None:
    """Initialises pystk2 for this process on first use (with or without graphics)."""
    mode = "render" if render else "none"
    if GAME.mode is not None and GAME.pid != os.getpid():
        raise GameSetupError(
            f"this process was forked from process {GAME.pid}, which runs the game: a forked "
            "child cannot run it (it shares the parent's X connection and GL context); start "
            "workers with multiprocessing's 'spawn' method, e.g. "
            "gymnasium.vector.AsyncVectorEnv(fns, context='spawn'), or use "
            "gymnasium.make_vec / jaxkart.env.make_vector_env")
    if GAME.mode is None:
        ensure_assets()
        import pystk2

        pystk2.set_log_level(pystk2.LogLevel.error)
        if render:
            GAME.display = XvfbDisplay(width, height)
            os.environ["DISPLAY"] = GAME.display.start()
            # Mesa's llvmpipe stalls for seconds to minutes on new scenery while the game's
            # anisotropic texture filtering is on (perf: a tight loop in its JIT-compiled
            # fragment code, not shader compilation). Without the extension the game cannot
            # turn it on: no stalls, ~6 ms of CPU per frame, ten times softpipe's speed.
            os.environ.setdefault("MESA_EXTENSION_OVERRIDE", "-GL_EXT_texture_filter_anisotropic")
            os.environ.setdefault("XDG_RUNTIME_DIR", _runtime_dir())
            determinism.pin_renderer()  # the same frames with or without AVX-512
            config = pystk2.GraphicsConfig.ld()
            config.screen_width, config.screen_height = width, height
        else:
            config = pystk2.GraphicsConfig.none()
        if os.environ.get("JAXKART_WALL_CLOCK") != "1":
            # Before init, so that Irrlicht's timer starts on the virtual clock.
            game_clock.install()
        with _quiet_stdio():
            pystk2.init(config)
        atexit.register(_shutdown)
        GAME.mode, GAME.image_size, GAME.pid = mode, (width, height), os.getpid()
    elif GAME.mode != mode or (render and GAME.image_size != (width, height)):
        raise GameSetupError(
            f"this process already runs the game with render={GAME.mode == 'render'} at "
            f"{GAME.image_size}; pystk2 initialises once per process: make this environment in "
            "another process (jaxkart.env.make_vector_env runs one per process)")


def take_race(owner) -> None:
    """Makes `owner` the environment whose race runs in this process.

    pystk2 runs one race per process: an environment that was running one loses it (its race is
    stopped) and fails with a clear error if it is stepped again.
    """
    previous = GAME.owner
    if previous is not None and previous is not owner:
        previous._evicted()
    GAME.owner = owner


def _shutdown() -> None:
    """At exit: the game shuts down; its Xvfb ends with the process (parent-death signal).

    Stopping Xvfb here would make Xlib abort the exiting process ("XIO: fatal IO error").
    """
    import pystk2

    try:
        with _quiet_stdio():
            pystk2.clean()
    except Exception:
        pass


def release_game(owner: object) -> None:
    if GAME.owner is owner:
        GAME.owner = None


def _runtime_dir() -> str:
    path = Path(f"/tmp/jaxkart-runtime-{os.getuid()}")
    path.mkdir(mode=0o700, exist_ok=True)
    return str(path)


class _quiet_stdio:
    """Silences the game's start-up banner on fd 1/2 (it writes from C++)."""

    def __enter__(self):
        sys.stdout.flush()
        sys.stderr.flush()
        if os.environ.get("JAXKART_GAME_VERBOSE"):
            self.saved = None
            return self
        self.saved = (os.dup(1), os.dup(2))
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        os.close(devnull)
        return self

    def __exit__(self, *exc):
        if self.saved:
            os.dup2(self.saved[0], 1)
            os.dup2(self.saved[1], 2)
            os.close(self.saved[0])
            os.close(self.saved[1])
        return False
