"""What a lap depends on beyond its seed and actions: the machine's instruction set, and the
renderer's threads under load.

The frames come from Mesa's llvmpipe, which compiles its shaders for the host CPU, and the
policy's numbers from XLA, which does the same. Measured on this project's machines (an
AVX-512 Xeon; docs/environment.md, "Frames that depend only on the game"):

* llvmpipe limited to SSE4.1 (`GALLIUM_OVERRIDE_CPU_CAPS=sse4.1`) changed every frame of a
  coach lap (up to 177 pixels, by up to 66); limited to AVX2 (`=avx`) it changed none.
* XLA limited to SSE4.2 (`--xla_cpu_max_isa=SSE4_2`) changed the shipped DT's steer in 107 of 120
  steps (by up to 5e-7, enough to change a lap's step count later); limited to AVX2, none.

So both are pinned at the AVX2 level, which every x86-64 machine here has: a machine with
AVX-512 draws and decides exactly as one without it. llvmpipe also draws without its rasterizer
threads: with them, a heavily loaded machine sometimes drew a frame differently (6 of 63 laps;
none of 63 without them). A machine below AVX2, or with another Mesa,
pystk2 or jaxlib, may still differ; `machine()` describes the one a run was played on, and the
evaluation report says when its runs come from more than one.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import subprocess
from importlib import metadata

# llvmpipe's instruction set: "avx" keeps AVX and AVX2 and turns off AVX-512 (Mesa's
# GALLIUM_OVERRIDE_CPU_CAPS; read when the game's GL context starts).
RENDERER_CPU_CAPS = "avx"
# llvmpipe's rasterizer threads (LP_NUM_THREADS; by default one per core): none, the game's
# own thread draws. With its threads, under heavy load (two games beside 4 spinning processes)
# 6 of 63 laps of the shipped DT saw a frame drawn differently from a quiet play's (and then
# steered differently); without them 0 of 63 (python -m jaxkart.evaluation.stress, session 11).
# Quiet, both draw the same frames.
RENDERER_THREADS = "0"
# XLA CPU flags for a process that runs the policy next to the game: a single-threaded runtime
# (one action is a few hundred small ops, for which Eigen's thread pool costs more than it saves,
# and the game needs the other core) with code for AVX2 at most. Set them in XLA_FLAGS before
# JAX starts (`with_policy_xla_flags`); the worker pool does so for its workers.
POLICY_XLA_FLAGS = ("--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1 "
                    "--xla_cpu_max_isa=AVX2")
# What decides the frames and the policy's numbers (the fields of `machine()` hashed into its id).
_DECIDING = ("isa", "mesa", "pystk2", "jaxlib", "renderer_cpu_caps", "xla_flags")


def with_policy_xla_flags(xla_flags: str | None) -> str:
    """`xla_flags` (an XLA_FLAGS value) with POLICY_XLA_FLAGS appended unless already there."""
    xla_flags = (xla_flags or "").strip()
    if POLICY_XLA_FLAGS in xla_flags:
        return xla_flags
    return f"{xla_flags} {POLICY_XLA_FLAGS}".strip()


def pin_renderer() -> None:
    """Before the game starts its GL context: llvmpipe at RENDERER_CPU_CAPS, drawing in the
    game's thread (RENDERER_THREADS), unless the user set GALLIUM_OVERRIDE_CPU_CAPS or
    LP_NUM_THREADS."""
    os.environ.setdefault("GALLIUM_OVERRIDE_CPU_CAPS", RENDERER_CPU_CAPS)
    os.environ.setdefault("LP_NUM_THREADS", RENDERER_THREADS)


def _cpu() -> tuple[str, set[str]]:
    model, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    return model, flags


def _isa(flags: set[str]) -> str:
    """The instruction-set level the pinned renderer and XLA use on a CPU with `flags`."""
    if {"avx2", "fma"} <= flags:
        return "avx2"
    return "avx" if "avx" in flags else "sse"


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "absent"


def _mesa() -> str:
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f", "${Version}", "libgl1-mesa-dri"],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def _os() -> str:
    try:
        with open("/etc/os-release") as f:
            for line in f:
                if line.startswith("PRETTY_NAME="):
                    return line.split("=", 1)[1].strip().strip('"')
    except OSError:
        pass
    return platform.platform()


@functools.cache
def machine() -> dict:
    """This machine as far as a lap depends on it, with `id`: a hash of what decides the frames
    and the policy's numbers (the same id: the same laps, step for step)."""
    model, flags = _cpu()
    described = {
        "cpu": model, "isa": _isa(flags), "os": _os(), "mesa": _mesa(),
        "pystk2": _version("pysupertuxkart2"), "jaxlib": _version("jaxlib"),
        "renderer_cpu_caps": os.environ.get("GALLIUM_OVERRIDE_CPU_CAPS", RENDERER_CPU_CAPS),
        # not in the id: quiet, threads or none draw the same frames; it decides a loaded lap
        "renderer_threads": os.environ.get("LP_NUM_THREADS", RENDERER_THREADS),
        "xla_flags": with_policy_xla_flags(os.environ.get("XLA_FLAGS")),
    }
    text = json.dumps({k: described[k] for k in _DECIDING}, sort_keys=True)
    return {"id": hashlib.sha1(text.encode()).hexdigest()[:12], **described}
