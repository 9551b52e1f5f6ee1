"""The memory allocator of training processes and of the benchmark's part processes.

XLA CPU allocates every intermediate buffer of a step afresh with the C library's
`posix_memalign`. glibc serves large blocks with mmap and gives them back with munmap, so each
step page-faults all of its large intermediates anew; tcmalloc keeps the pages (measured: the
README's "Performance"). It must be preloaded before the process starts (LD_PRELOAD), so it is
chosen for a child process or by restarting this one (`reexec_with_tcmalloc`).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ALLOCATORS = ("system", "tcmalloc")
# Debian's libtcmalloc-minimal4 (scripts/setup.sh installs it).
TCMALLOC_PATHS = ("/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4",
                  "/usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4",
                  "/usr/lib/libtcmalloc_minimal.so.4")
_REEXEC = "JAXKART_MALLOC_REEXEC"  # set in a restarted process: it never restarts again


def check(allocator: str, what: str = "allocator") -> None:
    """Raises ValueError("<what> must be one of system, tcmalloc, not ...") for a bad name."""
    if allocator not in ALLOCATORS:
        raise ValueError(f"{what} must be one of {', '.join(ALLOCATORS)}, not {allocator!r}")


def tcmalloc_path() -> str | None:
    """The installed tcmalloc shared library, or None."""
    return next((p for p in TCMALLOC_PATHS if Path(p).exists()), None)


def child_env(env: dict, allocator: str) -> dict:
    """A copy of `env` whose processes use `allocator` ("system": as `env` has it)."""
    check(allocator)
    env = dict(env)
    if allocator == "tcmalloc":
        path = tcmalloc_path()
        if path is None:
            raise FileNotFoundError("tcmalloc is not installed: apt-get install "
                                    "libtcmalloc-minimal4 (scripts/setup.sh does)")
        preload = [p for p in env.get("LD_PRELOAD", "").split(os.pathsep) if p]
        if path not in preload:
            env["LD_PRELOAD"] = os.pathsep.join([path, *preload])
    return env


def loaded() -> str:
    """The allocator this process runs with: "tcmalloc" if the library is mapped, else "system"."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:  # not Linux
        maps = ""
    return "tcmalloc" if "libtcmalloc" in maps else "system"


def reexec_with_tcmalloc() -> None:
    """Restarts this Python program with tcmalloc preloaded, unless it has it already.

    For entry points whose steps allocate large buffers (train.py): call it first thing.
    JAXKART_MALLOC=system keeps the C library's allocator. Without tcmalloc installed it goes on
    with the system allocator and says so on stderr. Returns only if no restart is needed.
    """
    wanted = os.environ.get("JAXKART_MALLOC", "tcmalloc")
    try:
        check(wanted, "JAXKART_MALLOC")
    except ValueError as e:
        sys.exit(f"error: {e}")
    if wanted == "system" or loaded() == "tcmalloc" or os.environ.get(_REEXEC):
        return
    if tcmalloc_path() is None:
        print("note: tcmalloc is not installed (apt-get install libtcmalloc-minimal4): training "
              "runs with the system allocator, slower", file=sys.stderr)
        return
    env = child_env(os.environ, "tcmalloc")
    env[_REEXEC] = "1"  # one restart at most, even if the preload did not take
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)  # interpreter flags too
