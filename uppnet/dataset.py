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

from uppnet.augment import augment_query
from uppnet.data.pairs import load_pairs
from uppnet.sample import make_sample
from uppnet.train_config import AugmentConfig, SupervisionConfig
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError

# Distinct streams drawn from the same (seed, epoch, pair) key.
_ORDER_STREAM = 0
_AUGMENT_STREAM = 1
_SAMPLE_STREAM = 2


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
        index = self.pair_index(epoch, position)
        record = self.records[index]
        map_points = record.load_map()
        query_points = record.load_query()
        T = np.asarray(record.T, dtype=np.float64)
        if self.augment is not None:
            augment_rng = np.random.default_rng([self.seed, epoch, index, _AUGMENT_STREAM])
            augmented = augment_query(query_points, T, self.augment, augment_rng)
            query_points, T = augmented.points, augmented.T
        sample_rng = np.random.default_rng([self.seed, epoch, index, _SAMPLE_STREAM])
        sample = make_sample(map_points, query_points, T, self.model_config, self.supervision,
                             rng=sample_rng)
        return sample.to_torch()
