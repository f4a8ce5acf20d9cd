"""CountSketch of per-sample gradient blocks on the embedder's device.

The map is :mod:`amf_selector.countsketch`'s (one bucket and one sign per coordinate, a pure
function of ``(seed, k, coordinate)``), applied block by block: a block is the per-sample
gradient of one parameter for a few rows, ``(r, numel)``, and adding it to the rows' sketch is
one ``index_add_`` of the signed block into the k buckets. Nothing wider than one block is
ever formed, and blocks of one row may come in any order (the sum is the same map).

The buckets (int32) and signs (int8) of each parameter are made once, on the host, and kept
on the device: 5 bytes per sketched parameter (1.25 GB for 250 M parameters).
"""

from __future__ import annotations

import torch

from ..countsketch import check_sketch, countsketch_tables

__all__ = ["SKETCHES", "CountSketch"]

#: Sketches ``Embedder(sketch_kind=...)`` offers.
SKETCHES: tuple[str, ...] = ("countsketch",)


class CountSketch:
    """A seeded CountSketch of width ``k`` over the coordinates of one embedding.

    Parameters
    ----------
    k : int
        Sketch width (the selector's row width).
    seed : int
        Sketch seed: the same for every embedder of one ranking.
    """

    kind = "countsketch"

    def __init__(self, k: int, seed: int) -> None:
        self.k, self.seed = check_sketch(k, seed)
        self._tables: dict[tuple[int, int, torch.device], tuple[torch.Tensor, torch.Tensor]] = {}
        #: Largest block passed to :meth:`add_` so far, in bytes (what the memory bound caps).
        self.largest_block_bytes = 0

    def tables(
        self, offset: int, count: int, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Buckets (int32) and signs (int8) of coordinates ``offset .. offset + count - 1``."""
        key = (offset, count, device)
        if key not in self._tables:
            buckets, signs = countsketch_tables(self.k, self.seed, offset, count)
            self._tables[key] = (
                torch.from_numpy(buckets).to(device),
                torch.from_numpy(signs).to(device),
            )
        return self._tables[key]

    def add_(self, out: torch.Tensor, block: torch.Tensor, offset: int) -> None:
        """Add the sketch of ``block`` (coordinates ``offset ..``) to ``out``, in place.

        Parameters
        ----------
        out : torch.Tensor, shape (r, k)
            The rows' sketches so far.
        block : torch.Tensor, shape (r, count)
            Per-sample gradients of ``count`` consecutive coordinates; it is overwritten
            (signed in place: it is the caller's scratch).
        offset : int
            Coordinate of the block's first column.
        """
        self.largest_block_bytes = max(
            self.largest_block_bytes, block.numel() * block.element_size()
        )
        buckets, signs = self.tables(offset, int(block.shape[1]), block.device)
        block.mul_(signs)
        out.index_add_(1, buckets, block.to(out.dtype))
