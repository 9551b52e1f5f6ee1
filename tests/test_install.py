"""A normal (non-editable) install works outside the checkout: every module imports, and the
bench finds the presets it needs (they ship with the package)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parent.parent


def test_installed_package_imports_outside_the_checkout(tmp_path):
    # Built from a copy of what the package ships (a build writes build/ beside its sources).
    source = tmp_path / "src"
    for name in ("jaxkart", "configs"):
        shutil.copytree(ROOT / name, source / name,
                        ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    target = tmp_path / "site"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(source)], capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr[-2000:]
    code = (
        "import importlib, pkgutil, jaxkart\n"
        f"assert jaxkart.__file__.startswith({str(target)!r}), jaxkart.__file__\n"
        "names = [m.name for m in pkgutil.iter_modules(jaxkart.__path__)]\n"
        "for name in names: importlib.import_module('jaxkart.' + name)\n"
        "from jaxkart import bench\n"
        "config = bench.model_config('tiny', 8, frozen=True)\n"
        "assert config.model.frozen_encoder\n"
        "print('IMPORTED', len(names))\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300,
                         env=dict(os.environ, PYTHONPATH=str(target)))
    assert run.returncode == 0, run.stderr[-3000:]
    assert int(run.stdout.split("IMPORTED")[1]) >= 25
