"""Counter-based noise for ``sampled`` labels: a pure function of (seed, global row, element).

A ``sampled`` embedding hallucinates one action per state. Its noise must not depend on how a
batch is split into chunks, on the batch size, or on the device, so it cannot come from a
stateful generator (``torch.randn`` with a ``torch.Generator`` draws different numbers when the
chunking changes). Instead each element's uniform variate is a hash of ``(seed, row, element,
stream)``, computed with exact 64-bit integer tensor arithmetic (identical on CPU and GPU):

* the hash is the 32-bit "lowbias32" integer mixer (xor-shift, multiply, three rounds; a
  bijection on 32-bit words with good avalanche), applied as ``H(row_key ^ H(counter))``;
* ``row_key = H(H(H(seed_lo) ^ seed_hi) ^ row)``; ``counter = 2 * element + stream``;
* a uniform is ``(h + 0.5) / 2**32`` in float64 (never 0 or 1); a standard normal is
  Box-Muller of streams 0 and 1; a standard Laplace the inverse CDF of stream 0.

This is the torch counterpart of the JAX side's ``fold_in(key, row)`` rule; the numbers differ
from JAX's (a different generator), the contract is the same.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

__all__ = ["NOISE_KINDS", "row_noise"]

NoiseKind = Literal["normal", "laplace"]
#: Distributions :func:`row_noise` draws from.
NOISE_KINDS: tuple[str, ...] = ("normal", "laplace")

_MASK32 = 0xFFFFFFFF
_LOW16 = 0xFFFF
_MIX1 = 0x7FEB352D
_MIX2 = 0x846CA68B


def _mul32(x: torch.Tensor, c: int) -> torch.Tensor:
    """``(x * c) mod 2**32`` for int64 ``x`` in ``[0, 2**32)``, without int64 overflow.

    ``x * c`` can reach 2**64; split ``x`` into 16-bit halves so every product stays below
    2**48 (signed int64 overflow is not defined behaviour in torch's kernels).
    """
    lo = x & _LOW16
    hi = x >> 16
    return (lo * c + (((hi * c) & _LOW16) << 16)) & _MASK32


def _hash32(x: torch.Tensor) -> torch.Tensor:
    """Apply the lowbias32 mixer to int64 tensors holding 32-bit words."""
    x = x ^ (x >> 16)
    x = _mul32(x, _MIX1)
    x = x ^ (x >> 15)
    x = _mul32(x, _MIX2)
    return x ^ (x >> 16)


def _hash_int(value: int) -> int:
    """:func:`_hash32` of one Python int (for the seed, on the host)."""
    return int(_hash32(torch.tensor([value & _MASK32], dtype=torch.int64))[0])


def _uniforms(
    seed: int, rows: torch.Tensor, n_elements: int, stream: int, device: torch.device
) -> torch.Tensor:
    """Float64 uniforms in (0, 1), shape (len(rows), n_elements)."""
    seed = int(seed) & ((1 << 64) - 1)
    key = _hash_int(_hash_int(seed & _MASK32) ^ (seed >> 32))
    row_key = _hash32((rows.to(device=device, dtype=torch.int64) & _MASK32) ^ key)
    counters = 2 * torch.arange(n_elements, device=device, dtype=torch.int64) + stream
    bits = _hash32(row_key[:, None] ^ _hash32(counters & _MASK32)[None, :])
    return (bits.to(torch.float64) + 0.5) * (1.0 / 4294967296.0)


def row_noise(
    seed: int,
    rows: torch.Tensor,
    shape: tuple[int, ...],
    *,
    kind: str = "normal",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Draw standard noise for each global row index, independent of batching and device.

    Parameters
    ----------
    seed : int
        Seed of the draw (any integer; taken modulo 2**64).
    rows : torch.Tensor, shape (n,)
        Global row indices (integers below 2**32). Row ``r`` always gets the same numbers,
        whichever chunk or batch it is in.
    shape : tuple of int
        Shape of one row's noise (e.g. the action shape ``(A,)``).
    kind : {"normal", "laplace"}, optional
        ``normal``: N(0, 1) per element (Box-Muller); ``laplace``: Laplace(0, 1) per element
        (density ``exp(-|x|) / 2``).
    dtype : torch.dtype, optional
        Result dtype (the draw is made in float64).
    device : torch.device or str, optional
        Device of the result (default: that of ``rows``).

    Returns
    -------
    torch.Tensor, shape (n, *shape)
    """
    if kind not in NOISE_KINDS:
        raise ValueError(f"kind must be one of {NOISE_KINDS}; got {kind!r}")
    device = torch.device(device) if device is not None else rows.device
    n_elements = math.prod(shape)
    u1 = _uniforms(seed, rows, n_elements, 0, device)
    if kind == "normal":
        u2 = _uniforms(seed, rows, n_elements, 1, device)
        noise = torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * math.pi) * u2)
    else:
        centred = u1 - 0.5
        noise = -torch.sign(centred) * torch.log1p(-2.0 * centred.abs())
    return noise.reshape(rows.shape[0], *shape).to(dtype)
