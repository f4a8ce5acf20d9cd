"""Embeddings computed on a CUDA device into a loan at the PCIe link's speed.

A device-to-host copy into ordinary (pageable) memory runs at a fraction of the link's speed:
the driver stages it through a page-locked bounce buffer of its own. This package registers the
shared-memory segment a loan lives in with CUDA (once per segment, by cells of 16 MiB, undone on
client close or reconnect and at exit) and copies chunks into it asynchronously on a side stream,
double-buffered so that the next chunk's computation overlaps the previous chunk's copy; it falls
back to the plain copy, with one log line saying why, where that is not possible.

* :class:`PinnedCopy`: the chunk copy step used by ``amf_selector.torch.Embedder.write`` and
  ``amf_selector.jax.write_embeddings`` on a GPU (or anyone's own chunk loop).
* :func:`pinned_segments` / :class:`PinnedSegments`: the registry of registered cells.
* :mod:`~amf_selector.gpu.bindings`: the CUDA runtime calls, through torch or CuPy (imported only
  when a CUDA array is copied; this package imports neither).

See ``python/amf_selector/gpu/README.md``.
"""

from .bindings import Binding, CupyBinding, TorchBinding, binding_for, is_cuda_array
from .maps import Mapping, find_mapping, read_maps, still_mapped
from .pinned_copy import PinnedCopy, copy_plain
from .segments import (
    CELL_BYTES,
    NotPinnable,
    PinnedSegments,
    Registrar,
    RegistrationRefused,
    pinned_segments,
)

__all__ = [
    "CELL_BYTES",
    "Binding",
    "CupyBinding",
    "Mapping",
    "NotPinnable",
    "PinnedCopy",
    "PinnedSegments",
    "Registrar",
    "RegistrationRefused",
    "copy_plain",
    "TorchBinding",
    "binding_for",
    "find_mapping",
    "is_cuda_array",
    "pinned_segments",
    "read_maps",
    "still_mapped",
]
