"""Training without frames that have no ground truth of the configured classes
(``data.skip_empty``, on by default as in the authors' code).

The authors' ``stereo_dataset_template.prepare_data`` re-draws a uniformly random frame
(``np.random.randint(len)``, again and again) when a training frame has no GT box of
the configured classes left, so no such frame reaches a step and the epoch keeps its
length. :class:`RedrawEmpty` does the same with a reproducible draw: the k-th redraw
for index i is ``randint(len)`` of a generator seeded by ``(seed, i, k)``, so a frame
is replaced by the same frame in every epoch and on every process and worker (the
authors' draw differs between epochs; the distribution over a run is the same:
uniform over the frames with GT). Frames with GT are returned untouched, so a dataset
without empty frames trains exactly as without the wrapper.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["RedrawEmpty"]


class RedrawEmpty(torch.utils.data.Dataset):
    """``ds[i]``, or when it has no GT (``gt_classes`` empty) the first frame with GT
    among the seeded random redraws (see the module docstring). Raises
    :class:`ValueError` after ``len(ds)`` redraws without GT (naming ``name``)."""

    def __init__(self, ds, seed: int, name: str = "the training split"):
        self.ds, self.seed, self.name = ds, int(seed), name

    def __len__(self) -> int:
        return len(self.ds)

    def __getattr__(self, attr):  # frame_ids, classes, ...
        if attr in ("ds", "seed", "name"):
            raise AttributeError(attr)
        return getattr(self.ds, attr)

    def __getitem__(self, i: int) -> dict[str, Any]:
        s = self.ds[i]
        n = len(self.ds)
        for k in range(n):
            if len(s["gt_classes"]) > 0:
                return s
            j = int(np.random.default_rng([self.seed % 2**32, int(i), k]).integers(n))
            s = self.ds[j]
        if len(s["gt_classes"]) > 0:
            return s
        raise ValueError(f"{self.name}: {n} random frames in a row without ground truth of "
                         f"the configured classes (data.skip_empty re-draws such frames); "
                         f"check data.classes and data.max_truncation")
