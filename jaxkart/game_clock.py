"""The game's clock, driven by its steps: frames that depend only on the seed and the actions.

SuperTuxKart animates part of its scenery by the wall clock, not by the game's steps: Irrlicht's
virtual timer (`os::Timer`, read with `gettimeofday`) drives the wind and foliage shaders
(`Wind::update`, `sp_base.cpp`'s displacement and wind uniforms) and every scene-node animator
(`CSceneManager::OnAnimate`: the lighthouse's light, animated meshes such as the driver). The
game also draws some cosmetic state from the C library's `rand()` without seeding it per race
(`KartModel::reset` turns each wheel to a random angle, `Wind` draws its noise seed), so a
process's second race looks different from its first.

This module makes both a function of the race alone:
  * `install()` points the game library's `gettimeofday` (its GOT entry, so nothing else in the
    process is affected: Python's and JAX's clocks use `clock_gettime`) at a virtual clock;
  * `start_race(seed)` sets that clock to a fixed origin and seeds `rand()` with the race seed;
  * `advance(seconds)` moves the clock by one game step before the step is drawn.

So frame k of a race is drawn at k * step_size of virtual time, whatever the machine's speed.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import struct
from pathlib import Path

ORIGIN_US = 1_000_000_000 * 1_000_000  # the virtual clock's origin: 2001-09-09 (any fixed value)
_SYMBOL = b"gettimeofday"
_R_X86_64_GLOB_DAT, _R_X86_64_JUMP_SLOT = 6, 7


class GameClockError(RuntimeError):
    """The game's clock cannot be replaced here (an unexpected pystk2 build)."""


class _Timeval(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


_GETTIMEOFDAY = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(_Timeval), ctypes.c_void_p)


class _Clock:
    def __init__(self):
        self.now_us = ORIGIN_US  # read by the game's gettimeofday, set under the GIL
        self.installed: str | None = None  # the library whose clock was replaced
        self.calls = 0
        self.callback = _GETTIMEOFDAY(self._gettimeofday)  # kept alive: the game holds it

    def _gettimeofday(self, tv, tz) -> int:
        self.calls += 1
        if tv:
            now = self.now_us
            tv[0].tv_sec, tv[0].tv_usec = divmod(now, 1_000_000)
        return 0


CLOCK = _Clock()
_LIBC = ctypes.CDLL(None)  # the C library the game shares with this process (its rand())


def _elf_relocations(path: Path, symbol: bytes) -> list[int]:
    """Offsets (from the load base) of the GOT slots that `path`'s relocations bind to `symbol`."""
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
            raise GameClockError(f"{path} is not a 64-bit little-endian ELF file")
        (shoff,) = struct.unpack_from("<Q", data, 0x28)
        shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
        sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize)
                    for i in range(shnum)]
        slots = []
        for _, sh_type, _, _, offset, size, link, _, _, entsize in sections:
            if sh_type != 4:  # SHT_RELA
                continue
            symtab = sections[link]
            strtab = sections[symtab[6]]
            for r in range(size // (entsize or 24)):
                r_offset, r_info, _ = struct.unpack_from("<QQq", data, offset + r * 24)
                if (r_info & 0xFFFFFFFF) not in (_R_X86_64_JUMP_SLOT, _R_X86_64_GLOB_DAT):
                    continue
                (st_name,) = struct.unpack_from("<I", data, symtab[4] + (r_info >> 32) * 24)
                start = strtab[4] + st_name
                if data[start:data.find(b"\0", start)] == symbol:
                    slots.append(r_offset)
        return slots


def _load_base(path: Path) -> int:
    """The address at which this process mapped `path` (its first mapping, file offset 0)."""
    real = os.path.realpath(path)
    with open("/proc/self/maps") as maps:
        for line in maps:
            fields = line.split()
            if len(fields) >= 6 and os.path.realpath(fields[5]) == real and int(fields[2], 16) == 0:
                return int(fields[0].split("-")[0], 16)
    raise GameClockError(f"{path} is not mapped in this process")


def install() -> None:
    """Replaces the game library's gettimeofday with the virtual clock (once per process).

    Call it after `import pystk2` and before `pystk2.init`, so that Irrlicht's timer starts on
    the virtual clock.
    """
    if CLOCK.installed is not None:
        return
    import pystk2

    path = Path(pystk2.__file__)
    if os.uname().machine != "x86_64":
        raise GameClockError(f"the game clock supports x86_64 only, not {os.uname().machine}")
    slots = _elf_relocations(path, _SYMBOL)
    if not slots:
        raise GameClockError(f"{path} does not import gettimeofday: unexpected pystk2 build")
    base = _load_base(path)
    target = ctypes.cast(CLOCK.callback, ctypes.c_void_p).value
    page = mmap.PAGESIZE
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mprotect.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    for slot in slots:
        address = base + slot
        start = address & ~(page - 1)
        # PROT_READ | PROT_WRITE: the slot may sit in a read-only (RELRO) page.
        if libc.mprotect(start, page, 0x1 | 0x2) != 0:
            raise GameClockError(f"cannot make the game's GOT writable: "
                                 f"{os.strerror(ctypes.get_errno())}")
        ctypes.c_void_p.from_address(address).value = target
    CLOCK.installed = str(path)


def start_race(seed: int) -> None:
    """Before a race starts: the clock to its origin, the C library's rand() seeded by `seed`."""
    CLOCK.now_us = ORIGIN_US
    _LIBC.srand(ctypes.c_uint(int(seed) & 0xFFFFFFFF))


def advance(seconds: float) -> None:
    """Moves the virtual clock on by `seconds` (one game step, before the step is drawn)."""
    CLOCK.now_us += int(round(seconds * 1_000_000))


def now() -> float:
    """The virtual clock's time since its origin, in seconds."""
    return (CLOCK.now_us - ORIGIN_US) / 1e6
