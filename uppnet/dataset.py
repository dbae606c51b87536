"""A torch Dataset of augmented training samples over a pairs.jsonl index.

Sample ``i`` of epoch ``e`` on rank ``r`` of ``world_size`` is fully determined by
(seed, e, i, r, world_size): the epoch's pair order is a permutation drawn from (seed, e), each
rank takes every ``world_size``-th entry of it (the tail that does not divide evenly is dropped, so
every rank runs the same number of steps per epoch), and the augmentation and sample generators
are seeded by (seed, e, pair index). Nothing depends on the order in which samples are read, so a
resumed run sees exactly the samples an uninterrupted one would.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from uppnet.augment import augment_query, level_like_runtime, scale_like_runtime
from uppnet.data.pairs import load_pairs
from uppnet.sample import make_sample
from uppnet.train_config import AugmentConfig, SupervisionConfig
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError

# Distinct streams drawn from the same (seed, epoch, pair) key.
_ORDER_STREAM = 0
_AUGMENT_STREAM = 1
_SAMPLE_STREAM = 2
_WORKER_STREAM = 3


class PairDataset(torch.utils.data.Dataset):
    """Augmented training samples of one rank's shard of a pairs.jsonl index.

    ``dataset[i]`` (0 <= i < len(dataset)) is the ``sample.to_torch()`` of the i-th pair of this
    rank in the current epoch (``set_epoch``); ``sample_at_step(step)`` maps a global step counter
    onto (epoch, i) for step-based training loops.

    Args:
        index_path: the pairs.jsonl file.
        model_config: passed to ``make_sample`` (pyramid, grouping, submaps, ground truth).
        augment: query augmentation, or None for the unchanged pairs.
        supervision: what each sample supervises (passed to ``make_sample``).
        seed: the base seed of the pair order and of every augmentation.
        rank, world_size: the shard of this process (DistributedDataParallel).
        shuffle: draw a new pair order every epoch (False: the index order).
    """

    def __init__(self, index_path: str | Path, model_config: ModelConfig,
                 augment: AugmentConfig | None, seed: int = 0, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True, supervision: SupervisionConfig = SupervisionConfig()):
        if world_size < 1 or not 0 <= rank < world_size:
            raise UppnetError(f"dataset: bad shard rank {rank} of world size {world_size}")
        self.index_path = Path(index_path)
        self.records = load_pairs(self.index_path)
        if len(self.records) < world_size:
            raise UppnetError(f"the index holds {len(self.records)} pairs, fewer than the "
                              f"{world_size} processes that share it", self.index_path)
        self.model_config = model_config
        self.augment = augment
        self.supervision = supervision
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.shuffle = bool(shuffle)
        self.epoch = 0

    def __len__(self) -> int:
        """Samples of this rank per epoch (the same on every rank)."""
        return len(self.records) // self.world_size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def pair_index(self, epoch: int, position: int) -> int:
        """Index into ``records`` of this rank's ``position``-th sample of ``epoch``."""
        if not 0 <= position < len(self):
            raise IndexError(f"position {position} out of range for {len(self)} samples per epoch")
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch, _ORDER_STREAM]).permutation(len(self.records))
        else:
            order = np.arange(len(self.records))
        return int(order[position * self.world_size + self.rank])

    def __getitem__(self, position: int):
        return self.sample(self.epoch, position)

    def sample_at_step(self, step: int):
        """The sample of (0-based) training step ``step``: epoch = step // len, position = step % len."""
        epoch, position = divmod(int(step), len(self))
        return self.sample(epoch, position)

    def sample(self, epoch: int, position: int):
        """Load, augment and prepare one pair; returns ``make_sample(...).to_torch()``."""
        return self.numpy_sample(epoch, position).to_torch()

    def numpy_sample_at_step(self, step: int):
        """``sample_at_step`` before ``to_torch`` (the NumPy PairSample)."""
        epoch, position = divmod(int(step), len(self))
        return self.numpy_sample(epoch, position)

    def numpy_sample(self, epoch: int, position: int):
        """Load, augment and prepare one pair; returns the NumPy ``make_sample(...)``."""
        index = self.pair_index(epoch, position)
        record = self.records[index]
        map_points = record.load_map()
        query_points = record.load_query()
        T = np.asarray(record.T, dtype=np.float64)
        if self.augment is not None:
            augment_rng = np.random.default_rng([self.seed, epoch, index, _AUGMENT_STREAM])
            if self.augment.level_like_runtime:
                query_points, T = level_like_runtime(query_points, T, self.model_config.geometry.voxel)
            augmented = augment_query(query_points, T, self.augment, augment_rng)
            query_points, T = augmented.points, augmented.T
            if self.augment.scale_like_runtime:
                scaled = scale_like_runtime(map_points, query_points, T,
                                            self.model_config.geometry.voxel, self.augment)
                map_points, query_points, T = scaled.map_points, scaled.query_points, scaled.T
        sample_rng = np.random.default_rng([self.seed, epoch, index, _SAMPLE_STREAM])
        return make_sample(map_points, query_points, T, self.model_config, self.supervision,
                           rng=sample_rng)


class StepSamples(torch.utils.data.Dataset):
    """The samples of training steps ``first_step`` .. ``end_step - 1`` of a ``PairDataset``, as a
    map-style dataset for a ``torch.utils.data.DataLoader`` (item i = the NumPy PairSample of
    step first_step + i), so worker processes prepare the next steps while one trains. Each item
    depends only on (seed, step), whatever worker makes it, so worker count and prefetching do
    not change what a step sees.
    """

    def __init__(self, pairs: PairDataset, first_step: int, end_step: int):
        if not 0 <= first_step <= end_step:
            raise UppnetError(f"StepSamples: need 0 <= first_step <= end_step, got {first_step}, {end_step}")
        self.pairs = pairs
        self.first_step = int(first_step)
        self.end_step = int(end_step)

    def __len__(self) -> int:
        return self.end_step - self.first_step

    def __getitem__(self, item: int):
        if not 0 <= item < len(self):
            raise IndexError(f"step item {item} out of range for {len(self)} steps")
        return self.pairs.numpy_sample_at_step(self.first_step + item)


def keep_sample(sample):
    """DataLoader ``collate_fn``: the single sample unchanged (no batching)."""
    return sample


def seed_worker_from(seed: int):
    """A DataLoader ``worker_init_fn`` that seeds NumPy, ``random`` and torch of worker w from
    (seed, w) and gives the worker one torch thread (the samples use explicit generators; this
    makes anything else a worker draws reproducible too)."""
    return _WorkerSeeder(int(seed))


class _WorkerSeeder:
    """Picklable worker_init_fn (see ``seed_worker_from``)."""

    def __init__(self, seed: int):
        self.seed = seed

    def __call__(self, worker_id: int) -> None:
        import random

        words = np.random.SeedSequence([self.seed, _WORKER_STREAM, int(worker_id)]).generate_state(2)
        np.random.seed(int(words[0]))
        random.seed(int(words[1]))
        torch.manual_seed(int(words[0]))
        torch.set_num_threads(1)


def step_loader(pairs: PairDataset, first_step: int, end_step: int, num_workers: int,
                prefetch_factor: int, seed: int) -> torch.utils.data.DataLoader:
    """A DataLoader over ``StepSamples(pairs, first_step, end_step)`` in step order yielding
    NumPy PairSamples; ``num_workers`` processes (0: in this process), each seeded by
    ``seed_worker_from(seed)``."""
    options = {}
    if num_workers > 0:
        options = dict(prefetch_factor=prefetch_factor, persistent_workers=False,
                       worker_init_fn=seed_worker_from(seed))
    return torch.utils.data.DataLoader(StepSamples(pairs, first_step, end_step), batch_size=None,
                                       shuffle=False, num_workers=num_workers,
                                       collate_fn=keep_sample, **options)
