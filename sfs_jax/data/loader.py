"""Training and evaluation batches: grain for the training stream, a plain loop for evaluation.

The training stream is one global sequence: every epoch is a fresh permutation of the records
(seeded by ``(seed, epoch)``), consecutive slices of ``global_batch`` records form the steps, and
every record's augmentation draws from a generator seeded by ``(seed, position in the stream)``.
A host takes its rows ``[p·b, (p+1)·b)`` of every global batch, so the hosts' batches together are
exactly the single-host batch. Batch ``n`` is therefore a pure function of ``(seed, n)``: the
same for any number of grain workers, and a loader's whole state is the next step number.

grain's DataLoader hands worker ``w`` of ``W`` the sampler indices ``w, w+W, ...``, batches them
in the worker and returns the workers' batches round robin; ``_StreamSampler`` inverts that
arrangement so that output batch ``n`` holds the records of global step ``n``.

An unbounded source (``source.unbounded``, e.g. ``synthetic_stream``) has no epochs: the record at
stream position ``g = step·global_batch + row`` is ``source[stream_index(seed, g)]``, again a pure
function of ``(seed, step, row)`` (its loader state holds ``num_records = 0``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import grain.python as grain
import numpy as np

from sfs_jax.classes import IGNORE
from sfs_jax.data.synthetic.source import stream_index
from sfs_jax.data.transforms import AugmentConfig, augment, eval_transform

_STATE_KEYS = ("seed", "global_batch", "num_records")


def _ensure_absl_flags() -> None:
    """grain's worker processes read absl flags; outside ``absl.app`` they are unparsed."""
    from absl import flags

    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()


def epoch_permutation(seed: int, epoch: int, num_records: int) -> np.ndarray:
    """The record order of one epoch."""
    return np.random.default_rng([int(seed), 0, int(epoch)]).permutation(num_records)


def stream_record(seed: int, position: int, num_records: int,
                  perms: dict[int, np.ndarray] | None = None) -> int:
    """The record at ``position`` of the shuffled training stream: epoch by epoch through
    :func:`epoch_permutation`, or ``stream_index`` for an unbounded source (``num_records = 0``).
    ``perms`` keeps the last epochs' permutations between calls."""
    if num_records == 0:
        return stream_index(seed, position)
    epoch, pos = divmod(position, num_records)
    perm = None if perms is None else perms.get(epoch)
    if perm is None:
        perm = epoch_permutation(seed, epoch, num_records)
        if perms is not None:
            if len(perms) > 2:
                perms.clear()
            perms[epoch] = perm
    return int(perm[pos])


def record_rng(seed: int, position: int) -> np.random.Generator:
    """The augmentation generator of the record at ``position`` of the global stream."""
    return np.random.Generator(np.random.Philox(np.random.SeedSequence([int(seed), 1,
                                                                        int(position)])))


class _StreamSampler:
    """grain sampler: worker-local record index -> record of the global, per-epoch shuffled stream.

    Plain attributes only, so it pickles into grain's worker processes.
    """

    def __init__(self, *, num_records: int, seed: int, global_batch: int, local_batch: int,
                 process_index: int, workers: int, start_step: int, num_steps: int,
                 shuffle: bool = True):
        self.num_records, self.seed = int(num_records), int(seed)
        self.global_batch, self.local_batch = int(global_batch), int(local_batch)
        self.process_index, self.workers = int(process_index), max(int(workers), 1)
        self.start_step, self.num_steps = int(start_step), max(int(num_steps), 0)
        self.shuffle = shuffle
        rounds = math.ceil(self.num_steps / self.workers)
        self._len = rounds * self.workers * self.local_batch
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self._len

    def position(self, index: int) -> int:
        """Global stream position of worker-local record ``index``."""
        w, m = index % self.workers, index // self.workers
        k, j = divmod(m, self.local_batch)
        step = self.start_step + k * self.workers + w
        return step * self.global_batch + self.process_index * self.local_batch + j

    def record_key(self, position: int) -> int:
        if self.num_records and not self.shuffle:
            return position % self.num_records
        return stream_record(self.seed, position, self.num_records, self._perms)

    def __getitem__(self, index: int) -> grain.RecordMetadata:
        if not 0 <= index < self._len:
            raise IndexError(f"record {index} outside 0..{self._len - 1}")
        g = self.position(index)
        return grain.RecordMetadata(index=index, record_key=self.record_key(g),
                              rng=record_rng(self.seed, g))

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_perms": {}}

    def __repr__(self) -> str:
        return (f"_StreamSampler(num_records={self.num_records}, seed={self.seed}, "
                f"global_batch={self.global_batch}, local_batch={self.local_batch}, "
                f"process_index={self.process_index}, workers={self.workers}, "
                f"start_step={self.start_step}, num_steps={self.num_steps})")


class TrainTransform(grain.RandomMapTransform):
    """Picklable grain transform around ``transforms.augment`` (drops the item's name)."""

    def __init__(self, cfg: AugmentConfig):
        self.cfg = cfg

    def random_map(self, element: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        out = augment(element, rng, self.cfg)
        return {"image": out["image"], "label": out["label"]}


class TrainLoader:
    """Iterator of host batches ``{'image': uint8 [b,h,w,3], 'label': int32 [b,h,w]}``.

    ``get_state()`` is a small JSON-serialisable dict; ``set_state`` continues from it with the
    same batches (also with a different number of workers).
    """

    def __init__(self, source, *, seed: int, global_batch: int, num_steps: int,
                 augment_cfg: AugmentConfig, process_index: int = 0, process_count: int = 1,
                 num_workers: int = 0, prefetch: int = 2, read_threads: int = 1,
                 shuffle: bool = True):
        if global_batch <= 0:
            raise ValueError(f"data.batch_size must be positive, got {global_batch}")
        if process_count <= 0 or not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} outside 0..{process_count - 1}")
        if global_batch % process_count:
            raise ValueError(f"data.batch_size {global_batch} is not divisible by the "
                             f"{process_count} processes")
        self.unbounded = bool(getattr(source, "unbounded", False))
        if not self.unbounded and len(source) == 0:
            raise ValueError(f"empty data source {source!r}")
        self.source = source
        self.seed, self.global_batch, self.num_steps = int(seed), int(global_batch), int(num_steps)
        self.local_batch = global_batch // process_count
        self.process_index, self.process_count = int(process_index), int(process_count)
        self.augment_cfg = augment_cfg
        self.num_workers, self.prefetch = int(num_workers), max(int(prefetch), 1)
        self.read_threads = max(int(read_threads), 1)
        self.shuffle = shuffle
        self.step = 0
        self._iterator: Iterator[Any] | None = None

    def _start(self) -> Iterator[Any]:
        if self.num_workers > 0:
            _ensure_absl_flags()
        sampler = _StreamSampler(
            num_records=self._num_records(), seed=self.seed, global_batch=self.global_batch,
            local_batch=self.local_batch, process_index=self.process_index,
            workers=self.num_workers, start_step=self.step,
            num_steps=self.num_steps - self.step, shuffle=self.shuffle)
        loader = grain.DataLoader(
            data_source=self.source, sampler=sampler,
            operations=[TrainTransform(self.augment_cfg),
                        grain.Batch(self.local_batch, drop_remainder=True)],
            worker_count=self.num_workers, worker_buffer_size=self.prefetch,
            shard_options=grain.NoSharding(),
            read_options=grain.ReadOptions(num_threads=self.read_threads,
                                           prefetch_buffer_size=2 * self.local_batch))
        return iter(loader)

    def __iter__(self) -> TrainLoader:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self.step >= self.num_steps:
            self.close()
            raise StopIteration
        if self._iterator is None:
            self._iterator = self._start()
        batch = next(self._iterator)
        # Copies: the arrays may live in grain's shared memory.
        out = {"image": np.array(batch["image"], np.uint8),
               "label": np.array(batch["label"], np.int32)}
        del batch
        self.step += 1
        if self.step == self.num_steps:
            for _ in self._iterator:  # workers may have made up to W-1 extra batches: take them,
                pass  # so that their shared memory is released
            self.close()
        return out

    def __len__(self) -> int:
        return self.num_steps

    def _num_records(self) -> int:
        return 0 if self.unbounded else len(self.source)

    def get_state(self) -> dict[str, int]:
        return {"step": self.step, "seed": self.seed, "global_batch": self.global_batch,
                "num_records": self._num_records()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from ``state``; refuses a state of another seed, batch size or dataset."""
        mine = self.get_state()
        for key in _STATE_KEYS:
            if key in state and int(state[key]) != mine[key]:
                raise ValueError(f"loader state has {key}={state[key]} but this loader has "
                                 f"{key}={mine[key]}")
        step = int(state["step"])
        if not 0 <= step <= self.num_steps:
            raise ValueError(f"loader state step {step} outside 0..{self.num_steps}")
        self.close()
        self.step = step

    def close(self) -> None:
        """Stop grain's workers (a new iteration restarts them)."""
        self._iterator = None

    def __repr__(self) -> str:
        return (f"TrainLoader(step={self.step}/{self.num_steps}, batch={self.local_batch} of "
                f"{self.global_batch}, workers={self.num_workers}, source={self.source!r})")


def make_train_loader(data_config: Any, seed: int, *, num_steps: int, process_index: int = 0,
                      process_count: int = 1, batch_size: int | None = None,
                      source=None) -> TrainLoader:
    """The training stream of ``data_config`` (global batch ``batch_size or data.batch_size``;
    this host gets ``global / process_count`` rows of each)."""
    from sfs_jax.data import build_source

    source = source if source is not None else build_source(data_config, "train")
    return TrainLoader(
        source, seed=seed, global_batch=int(batch_size or data_config.batch_size),
        num_steps=num_steps, augment_cfg=AugmentConfig.from_data_config(data_config),
        process_index=process_index, process_count=process_count,
        num_workers=int(data_config.num_workers),
        prefetch=int(data_config.prefetch),
        read_threads=int(data_config.read_threads))


def eval_batches(data_config: Any, split: str, *, process_index: int = 0, process_count: int = 1,
                 batch_size: int | None = None, num_images: int = 0,
                 source=None) -> Iterator[dict[str, Any]]:
    """Whole evaluation images ``{'image': uint8 [n,h,w,3], 'label': int32 [n,h,w], 'name': [..]}``.

    Batches of 1, or of ``batch_size`` (default ``data.batch_size // process_count``) when every
    image has one size (``data.eval_size`` is set, or the source's images share a size). Host
    ``p`` takes images ``p, p + P, ...``; ``num_images`` > 0 keeps only the first ones. Every host
    yields the same number of batches of the same sizes (a collective evaluation would otherwise
    wait forever for the host that ran out): a host with one image fewer repeats an image with
    every label set to ``IGNORE`` and name ``None``, which counts nowhere.
    """
    from sfs_jax.data import build_source

    source = source if source is not None else build_source(data_config, split)
    size = tuple(int(v) for v in (data_config.eval_size or ()))
    if size and len(size) != 2:
        raise ValueError(f"data.eval_size must be () or (h, w), got {size}")
    fixed = bool(size) or getattr(source, "image_size", None) is not None
    if batch_size is None:
        batch_size = max(1, int(data_config.batch_size) // process_count) if fixed else 1
    total = len(source) if num_images <= 0 else min(num_images, len(source))
    indices = list(range(process_index, total, process_count))
    per_host = -(-total // process_count)
    padding = [None] * (per_host - len(indices)) if total else []
    indices = indices + padding
    for start in range(0, len(indices), batch_size):
        items = []
        for i in indices[start:start + batch_size]:
            item = eval_transform(source[0 if i is None else i], size or None)
            if i is None:
                item = {**item, "label": np.full_like(item["label"], IGNORE), "name": None}
            items.append(item)
        yield {"image": np.stack([it["image"] for it in items]),
               "label": np.stack([it["label"] for it in items]).astype(np.int32),
               "name": [it["name"] for it in items]}
