"""The npz file format of the offline mode (``amf-selector rank --input request.npz``)."""

from __future__ import annotations

from os import PathLike
from typing import Any

import numpy as np

from . import _encoding as enc

__all__ = ["load_request", "save_request"]

_SCALARS = ("objective", "noise_var", "prior_var", "normalize", "batch_size", "seed", "n_tasks")


def save_request(
    path: str | PathLike[str],
    *,
    objective: str = "amf",
    noise_var: float | None = None,
    prior_var: float | None = None,
    normalize: bool = True,
    batch_size: int = 1,
    seed: int = 0,
    n_tasks: int | None = None,
    **arrays: Any,
) -> None:
    """Write a ``rank`` request as an npz file for ``amf-selector rank --input``.

    Keys are the field names of the wire contract. Arrays are stored with their wire dtypes
    (float32 matrices and weights, uint32 ids) after the same checks as :meth:`Client.rank`.
    Scalar parameters are 0-d arrays: ``objective`` a string, ``noise_var`` and ``prior_var``
    float64 (omitted when ``None``: the selector's default), ``normalize`` bool, ``batch_size``,
    ``seed`` and ``n_tasks`` integers (``n_tasks`` defaults as in :meth:`Client.rank`).

    Parameters
    ----------
    path : str or path-like
        Output file (numpy appends ``.npz`` if missing).
    objective, noise_var, prior_var, normalize, batch_size, seed, n_tasks
        As in :meth:`amf_selector.Client.rank`.
    **arrays : array_like
        The request arrays by field name (``targets``, ``candidates``, ``candidate_block``,
        ``block_task`` required; ``conditioning``, ``target_weights``, ``target_tasks``,
        ``block_weight``, ``task_counts`` optional; ``None`` means absent).
    """
    checked = enc.prepare_arrays(arrays)
    params = enc.make_params(
        objective=objective,
        noise_var=noise_var,
        prior_var=prior_var,
        normalize=normalize,
        batch_size=batch_size,
        seed=seed,
        n_tasks=enc.default_n_tasks(checked) if n_tasks is None else n_tasks,
    )
    out: dict[str, np.ndarray] = {}
    for name, array in checked.items():
        wire = enc.spec(name).dtype.numpy
        out[name] = np.ascontiguousarray(array, dtype=wire) if array.dtype != wire else array
    out["objective"] = np.array(params.objective.wire_name)
    if noise_var is not None:
        out["noise_var"] = np.array(params.noise_var, dtype=np.float64)
    if prior_var is not None:
        out["prior_var"] = np.array(params.prior_var, dtype=np.float64)
    out["normalize"] = np.array(params.normalize, dtype=np.bool_)
    out["batch_size"] = np.array(params.batch_size, dtype=np.int64)
    out["seed"] = np.array(params.seed, dtype=np.int64 if params.seed < 1 << 63 else np.uint64)
    out["n_tasks"] = np.array(params.n_tasks, dtype=np.int64)
    np.savez(path, **out)  # type: ignore[arg-type]  # numpy stubs mistype **kwds


def load_request(path: str | PathLike[str]) -> dict[str, Any]:
    """Read a request npz file into keyword arguments for :meth:`Client.rank`.

    Parameters
    ----------
    path : str or path-like
        A file written by :func:`save_request` (or by any tool following the same keys).

    Returns
    -------
    dict
        Arrays by field name and the scalar parameters as Python values, so that
        ``client.rank(**load_request(path))`` sends the stored request.

    Raises
    ------
    ValueError
        If the file holds an unknown key.
    """
    fields: dict[str, Any] = {}
    with np.load(path, allow_pickle=False) as data:
        for key in data.files:
            value = data[key]
            if key in enc.ARRAY_NAMES:
                fields[key] = value
            elif key == "objective":
                fields[key] = str(value[()])
            elif key in ("noise_var", "prior_var"):
                fields[key] = float(value[()])
            elif key == "normalize":
                fields[key] = bool(value[()])
            elif key in ("batch_size", "seed", "n_tasks"):
                fields[key] = int(value[()])
            else:
                known = ", ".join((*enc.ARRAY_NAMES, *_SCALARS))
                raise ValueError(f"{path}: unknown key {key!r}; known keys are {known}")
    return fields
