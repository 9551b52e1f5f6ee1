"""The episode store: one folder of plain `.npy` arrays per episode, written atomically.

Layout of a store (a directory)::

    <store>/
      episode_00000/            one finished episode (a directory)
        meta.json               controller, noise, seed, track, steps, return, finished, ...
        images.npy              uint8   [T, 96, 128, 3]   o_t's rendered frame (absent if not rendered)
        velocity.npy            float32 [T, 3]            o_t's kart velocity, world frame
        rotation.npy            float32 [T, 4]            o_t's kart rotation quaternion
        actions.npy             float32 [T, 4]            a_t = (steer, acceleration, drift, brake)
        rewards.npy             float32 [T]               r_t, earned by applying a_t to o_t
        returns_to_go.npy       float32 [T]               sum_{t' >= t} r_t'
        aim_points.npy          float32 [T, 2]            exact aim point at o_t (optional)
        expert_actions.npy      float32 [T, 4]            the coach's action at o_t (closed loop)
        expert_acted.npy        uint8   [T]               1 where the coach's action ran (closed loop)
      .episode_00001.tmp-...    an episode being written (ignored, removed on resume)

Step t of an episode is aligned: a_t was chosen from o_t, and r_t is what stepping a_t earned.
An episode is written under a temporary name and renamed into place, so a reader sees either
the whole episode or nothing. Arrays are opened memory-mapped (`np.load(mmap_mode="r",
allow_pickle=False)`): reading a window of an episode reads only that window from disk.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import uuid
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxkart import fileio

FORMAT_VERSION = 1
META_FILE = "meta.json"
EPISODE_PREFIX = "episode_"
TMP_PREFIX = "."
ACTION_NAMES = ("steer", "acceleration", "drift", "brake")

# np.load parses each .npy header with ast.literal_eval, and CPython 3.11's compiler is not
# thread-safe there: grain's reader threads opening arrays at once crashed a training run
# ("SystemError: AST constructor recursion depth mismatch"). Every memory-mapped open goes
# through this lock (opening is cheap; reading the slices after it is not serialised).
_NPY_OPEN_LOCK = threading.Lock()


def open_memmap(path) -> np.ndarray:
    """np.load(path, mmap_mode="r", allow_pickle=False), safe to call from several threads."""
    with _NPY_OPEN_LOCK:
        return np.load(path, mmap_mode="r", allow_pickle=False)


# name -> (dtype, trailing shape); T is the leading dimension of every array.
ARRAY_SPECS: dict[str, tuple[np.dtype, tuple[int, ...] | None]] = {
    "images": (np.dtype(np.uint8), None),  # trailing shape (H, W, 3) is recorded in meta
    "velocity": (np.dtype(np.float32), (3,)),
    "rotation": (np.dtype(np.float32), (4,)),
    "actions": (np.dtype(np.float32), (len(ACTION_NAMES),)),
    "rewards": (np.dtype(np.float32), ()),
    "returns_to_go": (np.dtype(np.float32), ()),
    "aim_points": (np.dtype(np.float32), (2,)),  # exact aim point at o_t (privileged; optional)
    # Closed-loop episodes (a learner drove, the coach labelled every step; optional):
    "expert_actions": (np.dtype(np.float32), (len(ACTION_NAMES),)),  # the coach's a_t at o_t
    "expert_acted": (np.dtype(np.uint8), ()),  # 1 where the coach's action was executed
}
REQUIRED_ARRAYS = ("velocity", "rotation", "actions", "rewards", "returns_to_go")


def episode_name(index: int) -> str:
    """The directory name of the episode with schedule index `index`."""
    return f"{EPISODE_PREFIX}{index:05d}"


def returns_to_go(rewards: np.ndarray) -> np.ndarray:
    """Suffix sums of `rewards` [T] including the current step: rtg[t] = sum(rewards[t:]).

    Accumulated in float64 so long episodes do not drift, returned as float32 [T].
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    return np.cumsum(rewards[::-1])[::-1].astype(np.float32)


def cap_progress(rewards: np.ndarray, limit: float) -> np.ndarray:
    """Rewards (-1 per step + new best progress) recomputed with the progress capped at `limit`.

    The cumulative progress is sum(rewards + 1) up to each step; a reward is -1 plus the step's
    increase of min(progress, limit). Returns float32 [T] (unchanged where under the cap).
    """
    rewards = np.asarray(rewards, np.float64)
    progress = np.minimum(np.cumsum(rewards + 1.0), float(limit))
    return (np.diff(progress, prepend=0.0) - 1.0).astype(np.float32)


def rewrite_rewards(episode_dir: str | os.PathLike, rewards: np.ndarray,
                    meta_updates: Mapping) -> None:
    """Replaces a finished episode's rewards, returns-to-go and meta, each file atomically.

    Every file is written next to its target and renamed over it, so a kill leaves each file
    either old or new; rerunning the same repair finishes it.
    """
    episode_dir = Path(episode_dir)
    rewards = np.asarray(rewards, np.float32)
    old = np.load(episode_dir / "rewards.npy", allow_pickle=False)
    if old.shape != rewards.shape:
        raise ValueError(f"{episode_dir}: {len(rewards)} rewards for {len(old)} steps")
    for key, value in (("rewards", rewards), ("returns_to_go", returns_to_go(rewards))):
        tmp = episode_dir / f"{TMP_PREFIX}{key}.npy"
        _save_npy_durably(tmp, value)
        os.replace(tmp, episode_dir / f"{key}.npy")
    meta = json.loads((episode_dir / META_FILE).read_text())
    meta.update(meta_updates)
    tmp = episode_dir / f"{TMP_PREFIX}{META_FILE}"
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, episode_dir / META_FILE)
    fileio.fsync_path(episode_dir)


def write_episode(store_dir: str | os.PathLike, name: str, arrays: Mapping[str, np.ndarray],
                  meta: Mapping) -> Path:
    """Writes one episode atomically and returns its directory.

    `arrays` holds the arrays of ARRAY_SPECS (images optional); `returns_to_go` is computed from
    `rewards` when missing. Refuses to overwrite an episode that already exists.
    """
    store_dir = Path(store_dir)
    store_dir.mkdir(parents=True, exist_ok=True)
    final = store_dir / name
    if final.exists():
        raise FileExistsError(f"episode {final} already exists; refusing to overwrite it")
    arrays = dict(arrays)
    if "returns_to_go" not in arrays:
        arrays["returns_to_go"] = returns_to_go(arrays["rewards"])
    steps = len(arrays["rewards"])
    for key in arrays:
        if key not in ARRAY_SPECS:
            raise ValueError(f"unknown episode array {key!r}; expected one of {sorted(ARRAY_SPECS)}")
    for key in REQUIRED_ARRAYS:
        if key not in arrays:
            raise ValueError(f"episode is missing the array {key!r}")

    tmp = store_dir / f"{TMP_PREFIX}{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        meta = dict(meta)
        meta.update(format_version=FORMAT_VERSION, name=name, steps=steps,
                    arrays=sorted(arrays))
        for key, value in arrays.items():
            dtype, _ = ARRAY_SPECS[key]
            value = np.ascontiguousarray(value, dtype=dtype)
            if len(value) != steps:
                raise ValueError(f"array {key!r} has {len(value)} steps, rewards have {steps}")
            if key == "images":
                meta["image_shape"] = list(value.shape[1:])
            _save_npy_durably(tmp / f"{key}.npy", value)
        with open(tmp / META_FILE, "w") as f:
            json.dump(meta, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.rename(tmp, final)  # atomic: readers see the whole episode or nothing
        fileio.fsync_path(store_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _save_npy_durably(path: Path, value: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, value, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


class EpisodeError(ValueError):
    """An episode that cannot be read (a clear, one-line reason naming its file)."""


def read_meta(path: str | os.PathLike) -> dict:
    """The meta.json of the episode directory `path`; raises EpisodeError naming the file."""
    file = Path(path) / META_FILE
    try:
        with open(file) as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise EpisodeError(f"{file} cannot be read ({_one_line(e)}): check the store with "
                           f"python collect.py --validate {Path(path).parent}") from None
    if not isinstance(meta, dict):
        raise EpisodeError(f"{file} holds a {type(meta).__name__}, not an episode's metadata: "
                           f"check the store with python collect.py --validate "
                           f"{Path(path).parent}")
    return meta


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())[:300] or type(error).__name__


@dataclass
class Episode:
    """One stored episode; its arrays are memory-mapped on first access (nothing read eagerly)."""

    path: Path
    meta: dict
    _arrays: dict = field(default_factory=dict, repr=False)

    @classmethod
    def open(cls, path: str | os.PathLike) -> Episode:
        """The episode at `path`; raises EpisodeError (one line, naming the file) on a meta.json
        that cannot be read."""
        path = Path(path)
        return cls(path=path, meta=read_meta(path))

    def __len__(self) -> int:
        return int(self.meta["steps"])

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def has_images(self) -> bool:
        return "images" in self.meta.get("arrays", [])

    def array(self, key: str) -> np.ndarray:
        """The memory-mapped array `key` (see ARRAY_SPECS); slicing it reads only that slice."""
        if key not in self._arrays:
            file = self.path / f"{key}.npy"
            if not file.exists():
                raise KeyError(f"episode {self.path} has no array {key!r}")
            self._arrays[key] = open_memmap(file)
        return self._arrays[key]

    images = property(lambda self: self.array("images"))
    velocity = property(lambda self: self.array("velocity"))
    rotation = property(lambda self: self.array("rotation"))
    actions = property(lambda self: self.array("actions"))
    rewards = property(lambda self: self.array("rewards"))
    returns_to_go = property(lambda self: self.array("returns_to_go"))


class EpisodeStore:
    """The finished episodes of a store directory, sorted by name. Temporary entries are ignored."""

    def __init__(self, store_dir: str | os.PathLike):
        self.root = Path(store_dir)
        if self.root.exists() and not self.root.is_dir():
            raise FileNotFoundError(f"episode store {self.root} is a file, not a store "
                                    f"directory; give the directory collect.py wrote")
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"episode store {self.root} does not exist; create it with collect.py")
        self.names = finished_episode_names(self.root)

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> Episode:
        return Episode.open(self.root / self.names[index])

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self[i]


def finished_episode_names(store_dir: str | os.PathLike) -> list[str]:
    """Names of the complete episodes (renamed into place, with meta.json) in a store, sorted."""
    store_dir = Path(store_dir)
    if not store_dir.is_dir():
        return []
    return sorted(p.name for p in store_dir.iterdir()
                  if p.name.startswith(EPISODE_PREFIX) and (p / META_FILE).is_file())


def remove_partial_episodes(store_dir: str | os.PathLike,
                            names: Iterable[str] | None = None) -> list[str]:
    """Deletes temporary entries left by an interrupted writer; returns their names.

    names: only those of these episodes (a collection shard's own: other shards filling the
    same store may be writing theirs). None: every one.
    """
    store_dir = Path(store_dir)
    if not store_dir.is_dir():
        return []
    own = None if names is None else {TMP_PREFIX + name + ".tmp-" for name in names}
    removed = []
    for p in store_dir.iterdir():
        if own is not None and p.name[:p.name.find(".tmp-") + 5] not in own:
            continue
        if p.name.startswith(TMP_PREFIX + EPISODE_PREFIX) and ".tmp-" in p.name:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
    return sorted(removed)


def check_episode(path: str | os.PathLike) -> list[str]:
    """Every problem found in one episode directory (empty list: the episode is valid).

    Checks meta.json, that every array loads without pickle, dtypes, shapes and lengths, finite
    values, and returns-to-go recomputed from the rewards. Reads the arrays but the images
    (whose header alone is checked), so it is cheap enough to run before every training.
    """
    path = Path(path)
    problems = []
    try:
        with open(path / META_FILE) as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        return [f"meta.json unreadable: {_one_line(e)}"]
    if not isinstance(meta, dict):
        return [f"meta.json holds a {type(meta).__name__}, not an episode's metadata"]
    steps = meta.get("steps")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps <= 0:
        return [f"meta.json has no valid step count: {steps!r}"]
    arrays = meta.get("arrays", REQUIRED_ARRAYS)
    if not isinstance(arrays, list | tuple) or not all(isinstance(k, str) for k in arrays):
        return [f"meta.json has no valid list of arrays: {arrays!r}"]
    image_shape = meta.get("image_shape")
    if "images" in arrays and image_shape is not None and not (
            isinstance(image_shape, list) and len(image_shape) == 3
            and all(isinstance(x, int) and x > 0 for x in image_shape)):
        return [f"meta.json has no valid image_shape: {image_shape!r}"]
    loaded = {}
    for key in arrays:
        dtype, trailing = ARRAY_SPECS.get(key, (None, None))
        if dtype is None:
            problems.append(f"unknown array {key!r} in meta")
            continue
        try:
            arr = open_memmap(path / f"{key}.npy")
        except (OSError, ValueError, EOFError) as e:
            problems.append(f"{key}.npy unreadable: {_one_line(e)}")
            continue
        if key == "images":
            trailing = tuple(image_shape if image_shape is not None else arr.shape[1:])
            if len(trailing) != 3 or trailing[-1] != 3:
                problems.append(f"images.npy has shape {arr.shape}, expected [T, H, W, 3]")
                continue
        if arr.dtype != dtype:
            problems.append(f"{key}.npy has dtype {arr.dtype}, expected {dtype}")
        if arr.shape != (steps, *trailing):
            problems.append(f"{key}.npy has shape {arr.shape}, expected {(steps, *trailing)}")
            continue
        if key != "images":
            try:
                finite = np.isfinite(arr)
            except (OSError, ValueError, TypeError) as e:  # e.g. truncated since it was opened
                problems.append(f"{key}.npy unreadable: {_one_line(e)}")
                continue
            if not np.all(finite):
                bad = np.flatnonzero(~finite.reshape(len(arr), -1).all(axis=1))
                problems.append(f"{key}.npy has non-finite values (NaN or inf) at "
                                f"{len(bad)} step(s), the first {int(bad[0])}")
        loaded[key] = arr
    for key in REQUIRED_ARRAYS:
        if key not in arrays:
            problems.append(f"missing array {key!r}")
    if "rewards" in loaded and "returns_to_go" in loaded:
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite rewards: said above
            expected = returns_to_go(loaded["rewards"])
        if not np.allclose(loaded["returns_to_go"], expected, rtol=1e-5, atol=1e-2):
            problems.append("returns_to_go do not match the suffix sums of rewards")
        ret = meta.get("return", float(expected[0]))
        if (isinstance(ret, bool) or not isinstance(ret, int | float)
                or not np.isclose(float(expected[0]), ret, atol=1e-2)):
            problems.append(f"meta return {ret!r} != sum of rewards {expected[0]:.3f}")
    return problems


def validate_store(store_dir: str | os.PathLike) -> dict:
    """Checks every entry of a store; never raises on a bad file.

    Returns {"valid": [names], "corrupt": {name: [problems]}, "partial": [temporary entries],
    "steps": total steps of valid episodes}.
    """
    store_dir = Path(store_dir)
    report = {"valid": [], "corrupt": {}, "partial": [], "steps": 0}
    if store_dir.exists() and not store_dir.is_dir():
        raise FileNotFoundError(f"episode store {store_dir} is a file, not a store directory")
    if not store_dir.is_dir():
        raise FileNotFoundError(f"episode store {store_dir} does not exist")
    for p in sorted(store_dir.iterdir()):
        if p.name.startswith(TMP_PREFIX + EPISODE_PREFIX):
            report["partial"].append(p.name)
        elif p.name.startswith(EPISODE_PREFIX):
            problems = check_episode(p) if p.is_dir() else ["not a directory"]
            if problems:
                report["corrupt"][p.name] = problems
            else:
                report["valid"].append(p.name)
                with open(p / META_FILE) as f:
                    report["steps"] += int(json.load(f)["steps"])
    return report
