"""Episodes on disk -> fixed-shape numpy batches with a mask, through a grain pipeline.

Two kinds of example:

- sequences for the Decision Transformer: `length` consecutive steps of one episode (the whole
  episode, or a K-step window), padded to `length` with `mask` False on the padding::

      images          uint8   [L, 96, 128, 3]   (or image_embeddings float32 [L, D], frozen encoder)
      velocity        float32 [L, 3]
      rotation        float32 [L, 4]
      actions         float32 [L, 4]            steer, acceleration, drift, brake
      returns_to_go   float32 [L]               from the store (raw, unscaled)
      timesteps       int32   [L]               step index within the episode
      mask            bool    [L]               True on real steps

- single frames for the autoencoder: `images` uint8 [96, 128, 3] and `mask` bool []; for the
  aim-point planner also `aim_points` float32 [2] (the exact aim point stored with the frame).

Batches stack examples on a new leading axis. Shapes never change, so a jitted step compiles
once: training batches drop the remainder of the (infinitely repeated) stream, evaluation
batches are padded with fully masked examples.

The split into training and validation episodes is fixed by a seed and never depends on the
order episodes were collected in beyond their sorted names.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import grain
import numpy as np

from jaxkart import episode_store

SEQUENCE_KEYS = ("velocity", "rotation", "actions", "returns_to_go")
# data.action_labels: what a DT or BC learns to output where a closed-loop episode holds the
# coach's labels: the executed actions (the ODT way: true rewards, hindsight returns), the coach's
# actions (DAgger), or the coach's steer only (DAgger for the steering head).
ACTION_LABELS = ("executed", "expert", "expert_steer", "expert_steer_drift")


class DataError(ValueError):
    """The episode store cannot give what the config asks for (a clear, one-line reason)."""


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lives and how long it is; small and picklable (worker processes)."""

    store: str
    name: str
    steps: int
    drift: bool | None = None
    episode_return: float | None = None  # meta["return"]: the sum of the episode's rewards

    @property
    def path(self) -> Path:
        return Path(self.store) / self.name

    @property
    def key(self) -> str:
        """A name unique across stores (for the embedding cache)."""
        digest = hashlib.sha1(os.path.abspath(self.store).encode()).hexdigest()[:8]
        return f"{digest}_{self.name}"


def parse_stores(stores: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    """`"a,b"`, a path, or `["a", "b"]` -> ["a", "b"] (empty entries dropped)."""
    if isinstance(stores, os.PathLike):
        stores = [os.fspath(stores)]
    elif isinstance(stores, str):
        stores = stores.split(",")
    return [str(s).strip() for s in stores if s and str(s).strip()]


def list_episodes(stores: str | os.PathLike | Sequence[str], episode_filter: str = "all",
                  need_images: bool = True, image_shape: Sequence[int] | None = None,
                  check: bool = True) -> list[EpisodeRef]:
    """The finished episodes of one or more stores, in store order then name order.

    episode_filter: "all", "drift" or "nodrift" (by the episode's meta `drift` flag).
    check: first check every episode of the stores (`check_stores`), so that bad data is
    refused in one line before anything is written or trained. image_shape: the [H, W, 3] the
    model takes; the stored frames must have it.
    """
    stores = parse_stores(stores)
    if not stores:
        raise DataError("no episode store given: set --config.data.store=PATH[,PATH...]")
    if episode_filter not in ("all", "drift", "nodrift"):
        raise DataError(f"data.episode_filter must be all, drift or nodrift, not {episode_filter!r}")
    if check:
        check_stores(stores)
    episodes = []
    for store_dir in stores:
        try:
            store = episode_store.EpisodeStore(store_dir)
        except FileNotFoundError as e:
            raise DataError(str(e)) from None
        for name in store.names:
            try:
                episode = episode_store.Episode.open(store.root / name)
            except episode_store.EpisodeError as e:
                raise DataError(str(e)) from None
            drift = episode.meta.get("drift")
            if episode_filter == "drift" and drift is False:
                continue
            if episode_filter == "nodrift" and drift is not False:
                continue
            if need_images and not episode.has_images:
                raise DataError(f"episode {episode.path} has no images; training needs them: "
                                f"collect rendered episodes (--config.render=True)")
            if need_images and image_shape is not None:
                stored = tuple(episode.meta.get("image_shape") or episode.images.shape[1:])
                if stored != tuple(image_shape):
                    raise DataError(
                        f"episode {episode.path} has {'x'.join(map(str, stored))} images but "
                        f"model.image_shape is {tuple(image_shape)}: set "
                        f"--config.model.image_shape=\"{stored}\" to train on this store")
            ret = episode.meta.get("return")
            episodes.append(EpisodeRef(str(store_dir), episode.name, len(episode),
                                       None if drift is None else bool(drift),
                                       None if ret is None else float(ret)))
    if not episodes:
        raise DataError(f"no finished episodes ({episode_filter}) in {','.join(stores)}")
    return episodes


def check_stores(stores: Sequence[str | os.PathLike]) -> None:
    """Raises DataError naming the corrupt episodes of `stores` (episode_store.check_episode:
    meta.json, every array's header without pickle, dtypes, shapes, lengths, NaN or inf in the
    float arrays, returns-to-go), with what to do. Reads all but the images; nothing written."""
    for store_dir in stores:
        try:
            names = episode_store.EpisodeStore(store_dir).names
        except FileNotFoundError as e:
            raise DataError(str(e)) from None
        corrupt = {}
        for name in names:
            problems = episode_store.check_episode(Path(store_dir) / name)
            if problems:
                corrupt[name] = problems
        if corrupt:
            first, problems = next(iter(corrupt.items()))
            others = [n for n in corrupt if n != first]
            more = (f"; {len(others)} more corrupt: {', '.join(others[:5])}"
                    + (" ..." if len(others) > 5 else "")) if others else ""
            raise DataError(
                f"episode {Path(store_dir) / first} is corrupt ({'; '.join(problems)}){more}: "
                f"list them with python collect.py --validate {store_dir}, then move them out "
                f"of the store (collect.py recollects a missing episode)")


def split_episodes(episodes: Sequence[EpisodeRef], val_fraction: float,
                   seed: int) -> tuple[list[EpisodeRef], list[EpisodeRef]]:
    """Episode-level split: a seeded permutation, the first round(n * val_fraction) validate.

    At least one episode goes to each side when there are two or more. Both lists keep the
    episodes' original order.
    """
    n = len(episodes)
    if n < 2:
        raise DataError(f"need at least 2 episodes for a train/validation split, found {n}")
    num_val = min(max(int(round(n * val_fraction)), 1), n - 1)
    order = np.random.default_rng(seed).permutation(n)
    val = set(order[:num_val].tolist())
    return ([e for i, e in enumerate(episodes) if i not in val],
            [e for i, e in enumerate(episodes) if i in val])


# ----------------------------------------------------------------------------------------------
# Which steps each example holds: (episode index, start, stop), stop - start <= length.

def episode_windows(episodes: Sequence[EpisodeRef], length: int,
                    long_episodes: str = "error") -> list[tuple[int, int, int]]:
    """One window per episode covering all of it (whole-episode context)."""
    windows = []
    for i, episode in enumerate(episodes):
        if episode.steps > length:
            if long_episodes == "error":
                raise DataError(
                    f"episode {episode.path} has {episode.steps} steps, more than the context "
                    f"length {length}: raise --config.model.context_length or set "
                    f"--config.data.long_episodes=truncate|skip")
            if long_episodes == "skip":
                continue
        windows.append((i, 0, min(episode.steps, length)))
    if not windows:
        raise DataError(f"every episode is longer than the context length {length}")
    return windows


def sliding_windows(episodes: Sequence[EpisodeRef], length: int) -> list[tuple[int, int, int]]:
    """Every window ending at each step t: steps [max(0, t - length + 1), t + 1).

    Windows near the start are shorter than `length` (padded), as at inference time. Sampling
    these uniformly samples episodes in proportion to their length, as the original DT does.
    """
    return [(i, max(0, t - length + 1), t + 1)
            for i, episode in enumerate(episodes) for t in range(episode.steps)]


def tiled_windows(episodes: Sequence[EpisodeRef], length: int) -> list[tuple[int, int, int]]:
    """Non-overlapping windows covering each step exactly once (for validation)."""
    return [(i, start, min(start + length, episode.steps))
            for i, episode in enumerate(episodes) for start in range(0, episode.steps, length)]


def frame_index(episodes: Sequence[EpisodeRef]) -> list[tuple[int, int]]:
    """(episode index, step) of every frame."""
    return [(i, t) for i, episode in enumerate(episodes) for t in range(episode.steps)]


# ----------------------------------------------------------------------------------------------
# grain sources. They hold paths only and open episodes lazily, so they pickle cheaply into
# worker processes (a memory-mapped array would pickle as its whole contents).

class _LazyEpisodes:
    def __init__(self, episodes: Sequence[EpisodeRef]):
        self.episodes = list(episodes)
        self._open: dict[int, episode_store.Episode] = {}
        self._tables: dict[str, np.ndarray] = {}  # embedding tables read from a directory

    def __getstate__(self):
        return {"episodes": self.episodes}

    def __setstate__(self, state):
        self.__init__(state["episodes"])

    def episode(self, index: int) -> episode_store.Episode:
        if index not in self._open:
            self._open[index] = episode_store.Episode.open(self.episodes[index].path)
        return self._open[index]


class SequenceSource(_LazyEpisodes):
    """Random-access source of padded sequences (see the module docstring).

    windows: (episode index, start, stop) per example. pad_side "right" puts the steps first and
    padding after (causal attention never sees it); "left" puts padding first, as the original
    DT's evaluation does with a short history. image_source: "images" (uint8 frames), or a
    mapping / directory of cached embeddings keyed by EpisodeRef.key (float32 [T, D]).
    """

    def __init__(self, episodes: Sequence[EpisodeRef], windows: Sequence[tuple[int, int, int]],
                 length: int, pad_side: str = "right",
                 embeddings: Mapping[str, np.ndarray] | str | None = None,
                 action_labels: str = "executed",
                 weights: Mapping[str, np.ndarray] | None = None,
                 drift_onset_weight: float = 0.0, aim_points: bool = False):
        super().__init__(episodes)
        if not (drift_onset_weight >= 0 and math.isfinite(drift_onset_weight)):
            raise DataError(f"data.drift_onset_weight must be >= 0 (0: off), not "
                            f"{drift_onset_weight!r}")
        if pad_side not in ("left", "right"):
            raise DataError(f"data.pad_side must be left or right, not {pad_side!r}")
        if action_labels not in ACTION_LABELS:
            raise DataError(f"data.action_labels must be one of {', '.join(ACTION_LABELS)}, "
                            f"not {action_labels!r}")
        self.windows = [tuple(map(int, w)) for w in windows]
        self.length = int(length)
        self.pad_side = pad_side
        self.embeddings = embeddings
        self.action_labels = action_labels
        self.weights = weights
        self.drift_onset_weight = float(drift_onset_weight)
        self.aim_points = bool(aim_points)  # also each step's aim_points [L, 2] (model.aim_head)
        self._drift_weights: dict[int, np.ndarray] = {}

    def __getstate__(self):
        return {"episodes": self.episodes, "windows": self.windows, "length": self.length,
                "pad_side": self.pad_side, "embeddings": self.embeddings,
                "action_labels": self.action_labels, "weights": self.weights,
                "drift_onset_weight": self.drift_onset_weight, "aim_points": self.aim_points}

    def __setstate__(self, state):
        self.__init__(**state)

    def __len__(self) -> int:
        return len(self.windows)

    def _image_features(self, index: int, start: int, stop: int) -> tuple[str, np.ndarray]:
        if self.embeddings is None:
            return "images", self.episode(index).images[start:stop]
        key = self.episodes[index].key
        if isinstance(self.embeddings, str):  # opened once per episode, memory-mapped
            if key not in self._tables:
                self._tables[key] = episode_store.open_memmap(
                    os.path.join(self.embeddings, f"{key}.npy"))
            table = self._tables[key]
        else:
            table = self.embeddings[key]
        return "image_embeddings", np.asarray(table[start:stop], np.float32)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        index, start, stop = self.windows[i]
        episode = self.episode(index)
        steps = stop - start
        offset = 0 if self.pad_side == "right" else self.length - steps
        where = slice(offset, offset + steps)

        def padded(value: np.ndarray, dtype) -> np.ndarray:
            out = np.zeros((self.length, *value.shape[1:]), dtype)
            out[where] = value
            return out

        image_key, image_value = self._image_features(index, start, stop)
        example = {image_key: padded(image_value, image_value.dtype)}
        for key in SEQUENCE_KEYS:
            example[key] = padded(episode.array(key)[start:stop], np.float32)
        example["timesteps"] = padded(np.arange(start, stop, dtype=np.int32), np.int32)
        example["mask"] = padded(np.ones(steps, bool), bool)
        if self.weights is not None:  # per-step loss weights; 0 under the padding
            example["loss_weights"] = padded(
                self.weights[self.episodes[index].key][start:stop], np.float32)
        if self.action_labels != "executed":
            example["target_actions"] = padded(
                target_actions(episode, start, stop, self.action_labels), np.float32)
        if self.drift_onset_weight > 0:
            if index not in self._drift_weights:
                meta = episode.meta
                self._drift_weights[index] = drift_decision_weights(
                    np.asarray(episode.array("actions")[:, 2]), int(meta.get("hold_steps", 0)),
                    int(meta.get("cooldown_steps", 0)), self.drift_onset_weight)
            example["drift_weights"] = padded(self._drift_weights[index][start:stop],
                                              np.float32)
        if self.aim_points:
            example["aim_points"] = padded(episode.array("aim_points")[start:stop], np.float32)
        return example


def drift_decision_weights(drift: np.ndarray, hold_steps: int, cooldown_steps: int,
                           onset_weight: float) -> np.ndarray:
    """Per-step weights float32 [T] of the drift loss, for a DT that drives with a drift macro
    (controllers.DriftHold): there its drift output only decides whether a drift starts, at the
    steps no hold or cooldown dictates.

    drift: the executed drift flags [T] of an episode whose coach held each drift it started
    for hold_steps steps, then allowed none for cooldown_steps. Each onset (a drift at a free
    step) weighs onset_weight, the steps of its hold and cooldown after it weigh 0, every other
    step 1. hold_steps == 0 (the coach's own drifts, no macro): every step weighs 1.
    """
    weights = np.ones(len(drift), np.float32)
    if hold_steps <= 0:
        return weights
    t = 0
    while t < len(drift):
        if drift[t] > 0.5:
            weights[t] = onset_weight
            weights[t + 1:t + hold_steps + cooldown_steps] = 0.0
            t += hold_steps + cooldown_steps
        else:
            t += 1
    return weights


def target_actions(episode: episode_store.Episode, start: int, stop: int,
                   action_labels: str) -> np.ndarray:
    """The training targets of steps [start, stop): the executed actions, or where a
    closed-loop episode stored the coach's labels ("expert_actions"), the coach's actions
    ("expert": all four; "expert_steer": the steer only, the rest as executed;
    "expert_steer_drift": the steer and the coach's own drift decision, acceleration and brake
    as executed)."""
    executed = np.asarray(episode.array("actions")[start:stop], np.float32)
    if "expert_actions" not in episode.meta.get("arrays", ()):
        return executed  # the coach drove: its actions are the labels
    expert = np.asarray(episode.array("expert_actions")[start:stop], np.float32)
    if action_labels == "expert":
        return expert
    out = executed.copy()
    labelled = [0, 2] if action_labels == "expert_steer_drift" else [0]
    out[:, labelled] = expert[:, labelled]
    return out


class FrameSource(_LazyEpisodes):
    """Random-access source of single frames {images uint8 [H, W, 3], mask bool []}.

    aim_points: also give each frame's `aim_points` float32 [2] (the planner's target).
    """

    def __init__(self, episodes: Sequence[EpisodeRef], aim_points: bool = False):
        super().__init__(episodes)
        self.frames = frame_index(self.episodes)
        self.aim_points = bool(aim_points)

    def __getstate__(self):
        return {"episodes": self.episodes, "aim_points": self.aim_points}

    def __setstate__(self, state):
        self.__init__(**state)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        index, t = self.frames[i]
        example = {"images": np.array(self.episode(index).images[t]), "mask": np.array(True)}
        if self.aim_points:
            example["aim_points"] = np.array(self.episode(index).array("aim_points")[t],
                                             np.float32)
        return example


def require_array(episodes: Sequence[EpisodeRef], key: str, why: str) -> None:
    """Raises DataError naming the first episode whose store holds no array `key`."""
    for ref in episodes:
        try:
            meta = episode_store.Episode.open(ref.path).meta
        except episode_store.EpisodeError as e:
            raise DataError(str(e)) from None
        if key not in meta.get("arrays", []):
            raise DataError(f"episode {ref.path} has no {key}; {why}")


class HorizontalFlip(grain.transforms.RandomMap):
    """Mirrors a frame left-right with probability 1/2 (autoencoder and planner augmentation);
    a frame's aim point, if it has one, is mirrored with it (x changes sign, y stays)."""

    def random_map(self, example, rng: np.random.Generator):
        if rng.random() < 0.5:
            example = dict(example, images=np.ascontiguousarray(example["images"][:, ::-1]))
            if "aim_points" in example:
                example["aim_points"] = example["aim_points"] * np.array([-1, 1], np.float32)
        return example


class PaddedBatch:
    """grain batch_fn: stacks examples and pads to `batch_size` with zero, fully masked ones."""

    def __init__(self, batch_size: int):
        self.batch_size = batch_size

    def __call__(self, examples: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
        batch = {}
        for key in examples[0]:
            stacked = np.stack([e[key] for e in examples])
            pad = np.zeros((self.batch_size - len(examples), *stacked.shape[1:]), stacked.dtype)
            batch[key] = np.concatenate([stacked, pad])
        return batch


# ----------------------------------------------------------------------------------------------
# From a config to sources and iterators.

@dataclasses.dataclass
class Splits:
    """The training and validation sources of one run, and the episodes behind them."""

    train: SequenceSource | FrameSource
    val: SequenceSource | FrameSource
    train_episodes: list[EpisodeRef]
    val_episodes: list[EpisodeRef]


def top_by_return(episodes: Sequence[EpisodeRef], fraction: float) -> list[EpisodeRef]:
    """The best `fraction` of `episodes` by return (at least one), in their original order.

    Ties are broken by fewer steps, then by name, so the selection is deterministic.
    """
    if not 0.0 < fraction <= 1.0:
        raise DataError(f"data.top_fraction must be in (0, 1], not {fraction!r}")
    if fraction == 1.0:
        return list(episodes)
    missing = [e.name for e in episodes if e.episode_return is None]
    if missing:
        raise DataError(f"data.top_fraction needs episode returns; {missing[0]} has no "
                        "meta['return']: recollect it or set data.top_fraction=1")
    count = max(1, round(len(episodes) * fraction))
    ranked = sorted(episodes, key=lambda e: (-e.episode_return, e.steps, e.store, e.name))
    keep = {(e.store, e.name) for e in ranked[:count]}
    return [e for e in episodes if (e.store, e.name) in keep]


def upweighted_windows(episodes: Sequence[EpisodeRef], windows: Sequence[tuple[int, int, int]],
                       fraction: float, weight: int,
                       stores: set[str] | None = None) -> list[tuple[int, int, int]]:
    """`windows` (episode index, start, stop) with those of the best `fraction` of `episodes`
    by return (`top_by_return`) repeated `weight` times in all; the others appear once.

    stores: normalised store paths (`exempt_stores`); if given, only their episodes are ranked
    (the best fraction of a learner's rollouts, not of the coach's laps beside them)."""
    if isinstance(weight, bool) or not isinstance(weight, int) or weight < 1:
        raise DataError(f"data.upweight must be an integer >= 1, not {weight!r}")
    if not 0.0 <= fraction <= 1.0:
        raise DataError(f"data.upweight_fraction must be in [0, 1], not {fraction!r}")
    if weight == 1 or fraction == 0.0:
        return list(windows)
    ranked = [e for e in episodes if stores is None or _norm(e.store) in stores]
    if not ranked:
        raise DataError("data.upweight_stores holds no training episode: name stores that do")
    best = {(e.store, e.name) for e in top_by_return(ranked, fraction)}
    best_index = {i for i, e in enumerate(episodes) if (e.store, e.name) in best}
    extra = [w for w in windows if w[0] in best_index]
    return list(windows) + extra * (weight - 1)


def advantage_weights(episodes: Sequence[EpisodeRef], horizon: float, beta: float,
                      max_weight: float, bin_size: float = 5.0) -> dict[str, np.ndarray]:
    """Per-step loss weights, {EpisodeRef.key: float32 [steps]}, mean 1 over all the steps.

    A step's advantage A is how many steps sooner than the median of `episodes` at the same
    track position (bins of `bin_size` metres) it covered the next `horizon` metres (up to the
    finish); its weight is exp(A / beta), at most `max_weight`. A step whose episode never
    covered those metres (it did not finish) weighs 0. So among steps taken at one place, those
    followed by the fastest driving count most: the best pieces of every lap, whoever drove it.
    """
    if horizon <= 0 or beta <= 0 or max_weight <= 0:
        raise DataError(f"data.advantage_horizon, advantage_beta and advantage_max_weight must "
                        f"be > 0, not {horizon!r}, {beta!r}, {max_weight!r}")
    progress = {e.key: np.cumsum(np.asarray(episode_store.Episode.open(e.path).rewards,
                                            np.float64) + 1.0) for e in episodes}
    finish = max(float(p[-1]) for p in progress.values()) - 0.5  # metres: reached when finished
    times, bins = {}, {}
    for key, p in progress.items():
        start = np.concatenate([[0.0], p[:-1]])
        reached = np.searchsorted(p, np.minimum(start + horizon, finish))
        steps = np.arange(len(p))
        times[key] = np.where(reached < len(p), reached - steps + 1, np.inf)
        bins[key] = (start // bin_size).astype(np.int64)
    all_bins, all_times = np.concatenate(list(bins.values())), np.concatenate(list(times.values()))
    finite = np.isfinite(all_times)
    median = np.full(int(all_bins.max()) + 1, np.inf)
    for b in np.unique(all_bins[finite]):
        median[b] = np.median(all_times[finite & (all_bins == b)])
    weights = {}
    for key in progress:
        advantage = median[bins[key]] - times[key]  # -inf where this episode never got there
        weights[key] = np.minimum(np.exp(np.minimum(advantage / beta, 50.0)), max_weight)
    mean = float(np.mean(np.concatenate(list(weights.values()))))
    if mean <= 0:
        raise DataError("no training step covered data.advantage_horizon metres: lower it")
    return {key: (w / mean).astype(np.float32) for key, w in weights.items()}


def episode_splits(config) -> tuple[list[EpisodeRef], list[EpisodeRef]]:
    """The config's episodes (data.store, data.episode_filter) split by data.split_seed.

    With data.top_fraction < 1 only the best training episodes by return are kept (top-% behaviour
    cloning), among those of the stores data.top_exempt does not name (its stores' are all
    kept); the validation split is the same as without it.
    """
    episodes = list_episodes(config.data.store, config.data.episode_filter,
                             image_shape=config.model.image_shape)
    train, val = split_episodes(episodes, config.data.val_fraction, config.data.split_seed)
    exempt = exempt_stores(config.data.store, config.data.top_exempt)
    ranked = top_by_return([e for e in train if _norm(e.store) not in exempt],
                           config.data.top_fraction)
    keep = {(e.store, e.name) for e in ranked}
    return [e for e in train if _norm(e.store) in exempt or (e.store, e.name) in keep], val


def _norm(store: str) -> str:
    return os.path.normpath(store)


def exempt_stores(stores: str, exempt: str, key: str = "data.top_exempt") -> set[str]:
    """data.top_exempt's stores (comma-separated, each one of data.store's), normalised: all
    their training episodes stay whatever data.top_fraction keeps of the other stores'. (Also
    data.upweight_stores', named by `key` in the error.)"""
    names = {_norm(s) for s in parse_stores(stores)}
    out = {_norm(s) for s in parse_stores(exempt)}
    unknown = sorted(out - names)
    if unknown:
        raise DataError(f"{key} names {unknown[0]}, which is not one of data.store's "
                        f"stores ({', '.join(sorted(names))}): add it to data.store or drop it")
    return out


def create_splits(config, embeddings: Mapping[str, np.ndarray] | str | None = None) -> Splits:
    """The sources of config.task's examples (its `jaxkart.tasks.Task.splits`: frames, frames
    with their aim points, or sequences) over `episode_splits(config)`.

    embeddings: a frozen encoder's cached embeddings (see `SequenceSource`), for sequences.
    """
    from jaxkart import tasks  # here: the tasks build on this module

    train_episodes, val_episodes = episode_splits(config)
    return tasks.get(config.task).splits(config, train_episodes, val_episodes, embeddings)


def frame_splits(train_episodes: Sequence[EpisodeRef], val_episodes: Sequence[EpisodeRef],
                 aim_points: bool = False) -> Splits:
    """Single-frame sources (`FrameSource`) of both splits; aim_points: with their aim points."""
    return Splits(FrameSource(train_episodes, aim_points=aim_points),
                  FrameSource(val_episodes, aim_points=aim_points),
                  list(train_episodes), list(val_episodes))


def sequence_splits(config, train_episodes: Sequence[EpisodeRef],
                    val_episodes: Sequence[EpisodeRef],
                    embeddings: Mapping[str, np.ndarray] | str | None = None) -> Splits:
    """Sequence sources (`SequenceSource`) of both splits, windowed as config.data says.

    Sequences have model.context_length steps; whole episodes with data.pad_multiple > 0 have
    the longest episode's length rounded up to that multiple (at most model.context_length).
    """
    train_episodes, val_episodes = list(train_episodes), list(val_episodes)
    length = config.model.context_length
    max_steps = max(e.steps for e in train_episodes + val_episodes)
    if config.data.window == "episode":
        if config.data.long_episodes not in ("error", "truncate", "skip"):
            raise DataError(f"data.long_episodes must be error, truncate or skip, "
                            f"not {config.data.long_episodes!r}")
        train_windows = episode_windows(train_episodes, length, config.data.long_episodes)
        val_windows = episode_windows(val_episodes, length, config.data.long_episodes)
        max_steps = min(max_steps, length)
        multiple = config.data.pad_multiple
        if multiple > 0:  # pad to the longest episode (rounded up), not the whole context
            length = min(length, -(-max_steps // multiple) * multiple)
    elif config.data.window == "sliding":
        train_windows = sliding_windows(train_episodes, length)
        val_windows = tiled_windows(val_episodes, length)
    else:
        raise DataError(f"data.window must be episode or sliding, not {config.data.window!r}")
    only = config.data.upweight_stores
    train_windows = upweighted_windows(
        train_episodes, train_windows, config.data.upweight_fraction, config.data.upweight,
        exempt_stores(config.data.store, only, "data.upweight_stores") if only else None)
    if max_steps > config.model.max_timestep:
        raise DataError(f"an episode has {max_steps} steps, more than model.max_timestep "
                        f"{config.model.max_timestep}: raise --config.model.max_timestep")
    make = lambda episodes, windows, weights=None: SequenceSource(  # noqa: E731
        episodes, windows, length, config.data.pad_side, embeddings, config.data.action_labels,
        weights, config.data.get("drift_onset_weight", 0.0), bool(config.model.aim_head))
    if config.model.aim_head:
        require_array(train_episodes + val_episodes, "aim_points",
                      "model.aim_head learns the exact aim point of every step")
    weights = None
    if config.data.advantage_horizon > 0:  # training steps only: validation stays unweighted
        weights = advantage_weights(train_episodes, config.data.advantage_horizon,
                                    config.data.advantage_beta, config.data.advantage_max_weight)
    return Splits(make(train_episodes, train_windows, weights), make(val_episodes, val_windows),
                  train_episodes, val_episodes)


def train_dataset(source, *, batch_size: int, seed: int, horizontal_flip: bool = False,
                  num_epochs: int | None = None, num_workers: int = 0,
                  prefetch_buffer_size: int = 2, shard_index: int = 0,
                  shard_count: int = 1) -> grain.IterDataset:
    """Shuffled (reshuffled each epoch by `seed`), batched, prefetched training batches.

    Infinite unless num_epochs is given; the last partial batch of the stream is dropped so
    every batch has `batch_size` examples. num_workers > 0 reads in that many worker processes
    (the calling script needs an `if __name__ == "__main__"` guard).

    shard_count > 1 (one shard per training process): every shard follows the same shuffled
    stream and yields only its rows of each batch, [shard_index * b, (shard_index + 1) * b)
    with b = batch_size // shard_count, reading no other: the shards' batches stacked in
    shard order are the batches of one unsharded stream, so a run of several processes trains
    on what one process would, and the iterator's state (its step count) is the same in all.
    """
    if len(source) < batch_size:
        raise DataError(f"the training split has {len(source)} examples, fewer than the batch "
                        f"size {batch_size}")
    if not 0 <= shard_index < shard_count or batch_size % shard_count:
        raise DataError(f"the batch size {batch_size} does not split into {shard_count} "
                        f"shards (shard {shard_index})")
    dataset = grain.MapDataset.source(source).shuffle(seed=seed).repeat(num_epochs)
    if horizontal_flip:  # before sharding: each example's flip depends on its place in the stream
        dataset = dataset.random_map(HorizontalFlip(), seed=seed + 1)
    dataset = dataset.batch(batch_size // shard_count, drop_remainder=True)
    if shard_count > 1:
        # Batch s of the unsharded stream is local batches s*n .. s*n+n-1 of this one; shard p
        # takes the p-th of each group (lazily: the others' examples are never read).
        dataset = dataset[:len(dataset) // shard_count * shard_count][shard_index::shard_count]
    iter_dataset = dataset.to_iter_dataset(
        grain.ReadOptions(num_threads=max(1, prefetch_buffer_size),
                          prefetch_buffer_size=max(1, prefetch_buffer_size)))
    if num_workers > 0:
        iter_dataset = iter_dataset.mp_prefetch(grain.MultiprocessingOptions(
            num_workers=num_workers, per_worker_buffer_size=prefetch_buffer_size))
    return iter_dataset


def eval_batches(source, *, batch_size: int, max_batches: int = 0, shard_index: int = 0,
                 shard_count: int = 1) -> Iterator[dict]:
    """Every example of `source` once, in order, in padded batches (in-process, deterministic).

    shard_count > 1: of each batch, shard `shard_index`'s rows only (as `train_dataset`), padded
    to batch_size // shard_count; every shard yields as many batches.
    """
    dataset = grain.MapDataset.source(source).batch(
        batch_size, drop_remainder=False, batch_fn=PaddedBatch(batch_size))
    count = len(dataset) if max_batches <= 0 else min(max_batches, len(dataset))
    if shard_count == 1:
        for i in range(count):
            yield dataset[i]
        return
    local = batch_size // shard_count
    pad = PaddedBatch(local)
    for i in range(count):
        start = i * batch_size + shard_index * local
        examples = [source[j] for j in range(start, min(start + local, len(source)))]
        if not examples:  # past the end: all padding (a zero, fully masked example)
            examples = [{k: np.zeros_like(v) for k, v in source[0].items()}]
        yield pad(examples)


def train_iterator(config, source, shard_index: int = 0,
                   shard_count: int = 1) -> grain.DatasetIterator:
    """The config's infinite training iterator (checkpointable: get_state / set_state); with
    shard_count > 1, shard `shard_index`'s rows of each batch (see `train_dataset`).

    data.horizontal_flip mirrors the frames of the tasks whose examples are frames."""
    from jaxkart import tasks  # here: the tasks build on this module

    return iter(train_dataset(
        source, batch_size=config.data.batch_size, seed=config.data.shuffle_seed,
        horizontal_flip=tasks.get(config.task).flips_frames and config.data.horizontal_flip,
        num_workers=config.data.num_workers,
        prefetch_buffer_size=config.data.prefetch_buffer_size, shard_index=shard_index,
        shard_count=shard_count))
