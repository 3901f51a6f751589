"""A DistributedSampler that can resume in the middle of an epoch."""

from __future__ import annotations

from torch.utils.data import DistributedSampler


class ResumableDistributedSampler(DistributedSampler):
    """PyTorch's DistributedSampler (shuffled by ``seed + epoch``), able to skip the part of the
    current epoch that a resumed run has already consumed.

    A single process uses it too, with ``num_replicas=1, rank=0``, so both paths share one order.
    """

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int, drop_last: bool = True):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=drop_last)
        self.start_index = 0

    def set_start_index(self, index: int) -> None:
        """Skip the first ``index`` samples of this rank's share of the current epoch."""
        self.start_index = int(index)

    def __iter__(self):
        indices = list(super().__iter__())
        return iter(indices[self.start_index :])

    def __len__(self) -> int:
        return self.num_samples - self.start_index
