"""The pins that make a lap independent of the machine's instruction set (jaxkart.determinism)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxkart import determinism

ROOT = Path(__file__).parent.parent


def test_the_machine_id_follows_what_decides_a_lap(monkeypatch):
    determinism.machine.cache_clear()
    try:
        here = determinism.machine()
        assert determinism.machine() is here and len(here["id"]) == 12
        assert here["renderer_cpu_caps"] == os.environ.get("GALLIUM_OVERRIDE_CPU_CAPS", "avx")
        assert here["xla_flags"].endswith(determinism.POLICY_XLA_FLAGS)
        # The installed game and jaxlib by their distributions' names (none may read "absent").
        from importlib import metadata
        assert here["pystk2"] == metadata.version("pysupertuxkart2") != "absent"
        assert here["jaxlib"] == metadata.version("jaxlib")
        monkeypatch.setattr(determinism, "_cpu", lambda: ("another cpu", {"avx", "avx2", "fma",
                                                                           "avx512f"}))
        determinism.machine.cache_clear()
        wide = determinism.machine()  # AVX-512 or not, the pinned code is AVX2's
        monkeypatch.setattr(determinism, "_cpu", lambda: ("an old cpu", {"avx"}))
        determinism.machine.cache_clear()
        old = determinism.machine()
        assert wide["isa"] == "avx2" and old["isa"] == "avx" and wide["id"] != old["id"]
        monkeypatch.setattr(determinism, "_cpu", lambda: ("another cpu", {"avx", "avx2", "fma"}))
        monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
        determinism.machine.cache_clear()
        assert determinism.machine()["id"] != wide["id"]
        monkeypatch.delenv("XLA_FLAGS")
        determinism.machine.cache_clear()
        assert determinism.machine()["id"] == wide["id"]  # the CPU's name alone decides nothing
    finally:
        determinism.machine.cache_clear()


def test_policy_flags_pin_avx2_and_apply_once():
    flags = determinism.with_policy_xla_flags("--xla_dump_to=/tmp/x")
    assert "--xla_cpu_max_isa=AVX2" in flags and flags.startswith("--xla_dump_to=/tmp/x ")
    assert determinism.with_policy_xla_flags(flags) == flags


RENDER = """
from jaxkart.env import SuperTuxKartEnv
env = SuperTuxKartEnv(render=True, max_steps=5)
env.reset(seed=1)
env.step({"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0})
env.close()
"""


@pytest.mark.game
def test_the_renderer_runs_at_avx2_at_most():
    env = {k: v for k, v in os.environ.items() if k != "GALLIUM_OVERRIDE_CPU_CAPS"}
    env.update(GALLIUM_DUMP_CPU="1", JAXKART_GAME_VERBOSE="1")
    proc = subprocess.run([sys.executable, "-c", RENDER], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    # Mesa prints what llvmpipe may use: AVX-512 off whatever the CPU has, AVX2 where it has it.
    assert "util_cpu_caps.has_avx512f = 0" in out and "has_avx512f = 1" not in out, out[-3000:]
    if determinism.machine()["isa"] == "avx2":
        assert "util_cpu_caps.has_avx2 = 1" in out


THREADS = """
import os
from jaxkart.env import SuperTuxKartEnv
env = SuperTuxKartEnv(render=True, max_steps=5)
env.reset(seed=1)
env.step({"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0})
names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
print("RASTERIZERS", sum(n.startswith("llvmpipe") for n in names), os.environ["LP_NUM_THREADS"])
env.close()
"""


@pytest.mark.game
def test_the_renderer_draws_in_the_games_thread_unless_told_otherwise():
    # Rasterizer threads drew a frame differently under heavy load (jaxkart.determinism).
    def rasterizers(**extra):
        env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"} | extra
        proc = subprocess.run([sys.executable, "-c", THREADS], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=300)
        lines = [x for x in proc.stdout.splitlines() if x.startswith("RASTERIZERS ")]
        assert proc.returncode == 0 and lines, (proc.stdout + proc.stderr)[-3000:]
        return lines[-1].split()[1:]

    assert rasterizers() == ["0", "0"]
    assert rasterizers(LP_NUM_THREADS="2") == ["2", "2"]  # a user's choice is kept
    determinism.machine.cache_clear()
    assert determinism.machine()["renderer_threads"] == os.environ.get("LP_NUM_THREADS", "0")
