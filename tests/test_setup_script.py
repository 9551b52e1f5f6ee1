"""scripts/setup.sh on a machine that lacks the game's assets, with apt and dpkg stubbed.

A fresh machine has no supertuxkart-data: dpkg-query fails for it, and the script must go on
to install the pinned 1.4 build (or say in one line why it cannot), never stop silently.
"""

import os
import shutil
import stat
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _stub(bin_dir: Path, name: str, body: str) -> None:
    path = bin_dir / name
    path.write_text("#!/usr/bin/env bash\n" + body + "\n")
    path.chmod(path.stat().st_mode | stat.S_IEXEC)


def _run_setup(tmp_path: Path, madison: str) -> tuple[subprocess.CompletedProcess, str]:
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "setup.sh", repo / "scripts" / "setup.sh")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "apt.log"
    # Nothing is installed: dpkg-query fails for every package, as it does on a fresh machine.
    _stub(bin_dir, "dpkg-query", 'echo "dpkg-query: no packages found matching $3" >&2; exit 1')
    _stub(bin_dir, "apt-get", f'echo "apt-get $*" >> {log}')
    _stub(bin_dir, "apt-cache", f"printf '%s' '{madison}'")
    _stub(bin_dir, "sudo", 'exec "$@"')
    # The venv's Python stands in as a failure, so the script stops right after apt.
    _stub(bin_dir, "fake-python", "exit 3")
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}",
           "PYTHON": str(bin_dir / "fake-python")}
    proc = subprocess.run(["bash", str(repo / "scripts" / "setup.sh")], env=env,
                          capture_output=True, text=True, timeout=60)
    return proc, log.read_text() if log.exists() else ""


def test_fresh_machine_installs_the_pinned_assets(tmp_path):
    madison = ("supertuxkart-data | 1.4+dfsg-2 | http://deb.debian.org/debian bookworm/main "
               "all Packages\n")
    proc, apt = _run_setup(tmp_path, madison)
    # It got past apt to the venv (the stub Python's exit 3), having installed everything.
    assert proc.returncode == 3, (proc.returncode, proc.stdout, proc.stderr)
    install = [line for line in apt.splitlines() if " install " in line]
    assert len(install) == 1, apt
    for pkg in ("supertuxkart-data=1.4+dfsg-2", "xvfb", "libgl1-mesa-dri", "ffmpeg",
                "libtcmalloc-minimal4"):
        assert pkg in install[0].split(), install[0]


def test_no_1_4_assets_in_the_sources_is_one_clear_line(tmp_path):
    madison = "supertuxkart-data | 1.5-1 | http://deb.debian.org/debian trixie/main all Packages\n"
    proc, apt = _run_setup(tmp_path, madison)
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("setup: error:")]
    assert len(errors) == 1 and "found: 1.5-1" in errors[0], proc.stderr
    assert " install " not in apt
