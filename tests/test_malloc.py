"""jaxkart.malloc: train.py's restart with tcmalloc preloaded."""

from __future__ import annotations

import os
import subprocess
import sys

from jaxkart import malloc

CODE = ("import sys; from jaxkart import malloc; malloc.reexec_with_tcmalloc(); "
        "print(malloc.loaded(), sys.argv[1:])")


def _run(env_extra, *args):
    env = {k: v for k, v in os.environ.items()
           if k not in ("LD_PRELOAD", "JAXKART_MALLOC", "JAXKART_MALLOC_REEXEC")}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-c", CODE, *args], env=env, capture_output=True,
                          text=True, check=False, timeout=60)


def test_restarts_once_with_tcmalloc_keeping_the_arguments():
    assert malloc.tcmalloc_path() is not None, "scripts/setup.sh installs libtcmalloc-minimal4"
    proc = _run({}, "--x", "1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "tcmalloc ['--x', '1']"


def test_system_allocator_on_request_and_bad_value_is_one_line():
    proc = _run({"JAXKART_MALLOC": "system"})
    assert proc.returncode == 0 and proc.stdout.strip() == "system []", proc.stderr
    proc = _run({"JAXKART_MALLOC": "jemalloc"})
    assert proc.returncode != 0
    assert proc.stderr.strip() == ("error: JAXKART_MALLOC must be one of system, tcmalloc, "
                                   "not 'jemalloc'")


def test_no_restart_loop_when_the_preload_does_not_take():
    # The guard variable stands for "already restarted": no second exec, whatever is mapped.
    proc = _run({"JAXKART_MALLOC_REEXEC": "1"})
    assert proc.returncode == 0 and proc.stdout.strip() == "system []", proc.stderr
