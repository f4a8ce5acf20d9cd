"""Which space embedding rows live in: the parameters differentiated and the sketch applied.

Every row of one ranking (targets, candidates, conditioning) must come from the same
parameters and, when sketched, the same sketch (width k and seed): inner products between rows
of different spaces mean nothing, and the selector cannot tell. Both embedders
(:class:`amf_selector.torch.Embedder`, :class:`amf_selector.jax.Embedder`) describe their rows
by an :class:`EmbeddingSpace` (``embedder.space``); :func:`common_space` checks that the
embedders of one request agree, and passing the space to :meth:`amf_selector.Client.rank`
(``embedding_space=``) checks the request's width and echoes it in the
:class:`~amf_selector.Ranking` (``ranking.embedding_space``, also in ``to_dict()``), so the
answer records the seed and k it was computed with.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields
from typing import Any

__all__ = ["EmbeddingSpace", "common_space", "layout_fingerprint"]


def layout_fingerprint(entries: Iterable[tuple[str, tuple[int, ...]]]) -> str:
    """Return a short digest of the differentiated parameters: their names and shapes, in order.

    Parameters
    ----------
    entries : iterable of (name, shape)
        The parameters in the embedding's column order.

    Returns
    -------
    str
        16 hex digits of the SHA-256 of ``"name:shape;"`` per parameter.
    """
    digest = hashlib.sha256()
    for name, shape in entries:
        digest.update(f"{name}:{'x'.join(map(str, shape))};".encode())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class EmbeddingSpace:
    """The space of a set of loss-gradient embedding rows.

    Attributes
    ----------
    params : str
        What was differentiated: ``"last"``, ``"trainable"``, ``"all"`` or ``"names"`` (a
        list of layers or parameters); ``"features"`` / ``"output_gradient"`` for those
        embeddings (no parameters).
    n_parameters : int
        D, the number of differentiated parameters (the width before sketching).
    layout : str
        :func:`layout_fingerprint` of the differentiated parameters (names and shapes).
    sketch : str or None
        ``"countsketch"`` (:mod:`amf_selector.countsketch`) or None (exact rows).
    k : int or None
        Sketch width.
    seed : int or None
        Sketch seed.
    dim : int
        The row width the selector sees: ``k`` when sketched, else D (for features and output
        gradients, their width once known, else 0).
    """

    params: str
    n_parameters: int
    layout: str
    sketch: str | None = None
    k: int | None = None
    seed: int | None = None
    dim: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Return the fields as a JSON-ready dict."""
        return asdict(self)

    def describe(self) -> str:
        """One line: ``all 4,740 parameters (layout ...), countsketch k=1,024 seed=7``."""
        what = f"{self.params} {self.n_parameters:,} parameters (layout {self.layout})"
        if self.sketch is None:
            return f"{what}, exact"
        return f"{what}, {self.sketch} k={self.k:,} seed={self.seed}"


def common_space(*spaces: EmbeddingSpace) -> EmbeddingSpace:
    """Check that embedders of one request share a space; return it.

    Parameters
    ----------
    *spaces : EmbeddingSpace
        The spaces of the embedders of one request's rows (e.g. the targets' ``expected``
        embedder and the conditioning's ``demo`` embedder).

    Raises
    ------
    ValueError
        If two spaces differ, naming the first differing field and both values.
    """
    if not spaces:
        raise ValueError("common_space needs at least one EmbeddingSpace")
    first = spaces[0]
    for i, other in enumerate(spaces[1:], start=1):
        if not isinstance(other, EmbeddingSpace):
            raise TypeError(f"spaces[{i}] is a {type(other).__name__}, not an EmbeddingSpace")
        for f in fields(EmbeddingSpace):
            mine, theirs = getattr(first, f.name), getattr(other, f.name)
            if mine != theirs:
                raise ValueError(
                    f"embedding spaces differ in {f.name}: {mine!r} (spaces[0]) vs {theirs!r} "
                    f"(spaces[{i}]); rows of one ranking must share the differentiated "
                    "parameters and the sketch (width k and seed)"
                )
    return first
