"""The npz file format of the offline mode (``amf-selector rank --input request.npz``)."""

from __future__ import annotations

from os import PathLike
from typing import Any

import numpy as np

from . import _encoding as enc
from .wire import Kind

__all__ = ["load_request", "save_request"]

_SCALARS = (
    "kind",
    "objective",
    "noise_var",
    "prior_var",
    "normalize",
    "batch_size",
    "seed",
    "n_tasks",
    "temperature",
    "max_proxies",
    "kernel",
    "state_lengthscale",
    "task_lengthscale",
)
_FLOATS = ("noise_var", "prior_var", "temperature", "state_lengthscale", "task_lengthscale")
_INTS = ("batch_size", "seed", "n_tasks", "max_proxies")
_KINDS = ("rank", "pool", "gp")


def save_request(
    path: str | PathLike[str],
    *,
    kind: str = "rank",
    objective: str = "amf",
    noise_var: float | None = None,
    prior_var: float | None = None,
    normalize: bool = True,
    batch_size: int = 1,
    seed: int = 0,
    n_tasks: int | None = None,
    temperature: float | None = None,
    max_proxies: int = 0,
    kernel: str = "rbf",
    state_lengthscale: float | None = None,
    task_lengthscale: float | None = None,
    **arrays: Any,
) -> None:
    """Write a request as an npz file for ``amf-selector rank --input``.

    Keys are the field names of the wire contract. Arrays are stored with their wire dtypes
    (float32 matrices and weights, uint32 ids) after the same checks as the matching client
    method. Scalar parameters are 0-d arrays: ``kind`` a string (stored only for pool and GP
    requests; absent means ``"rank"``), ``objective`` a string, ``noise_var`` and ``prior_var``
    float64 (omitted when ``None``: the selector's default), ``normalize`` bool, ``batch_size``,
    ``seed`` and ``n_tasks`` integers (``n_tasks`` defaults as in :meth:`Client.rank`).
    Pool and GP requests also store ``temperature`` (float64, omitted when ``None``) and
    ``max_proxies``; GP requests ``kernel`` (a string), ``state_lengthscale`` and
    ``task_lengthscale`` (omitted when ``None``). Pool and GP requests store no ``n_tasks``
    (it is the first dimension of ``pool_embeddings`` / ``task_features``), and GP requests no
    ``normalize`` (the GP kernel is never normalised).

    Parameters
    ----------
    path : str or path-like
        Output file (numpy appends ``.npz`` if missing).
    kind : {"rank", "pool", "gp"}, optional
        Which request: :meth:`Client.rank` (default), :meth:`Client.rank_pool` or
        :meth:`Client.rank_gp`.
    objective, noise_var, prior_var, normalize, batch_size, seed, n_tasks
        As in :meth:`amf_selector.Client.rank`.
    temperature, max_proxies
        As in :meth:`amf_selector.Client.rank_pool` (pool and GP requests only).
    kernel, state_lengthscale, task_lengthscale
        As in :meth:`amf_selector.Client.rank_gp` (GP requests only).
    **arrays : array_like
        The request arrays by field name (``None`` means absent), those of the matching client
        method. An empty conditioning set of a pool or GP request is stored as such (explicitly
        empty), unlike an absent one.
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}; got {kind!r}")
    wire_kind = Kind.from_name(kind)
    if wire_kind is Kind.RANK:
        for name, value in (
            ("temperature", temperature),
            ("state_lengthscale", state_lengthscale),
            ("task_lengthscale", task_lengthscale),
        ):
            if value is not None:
                raise TypeError(f"{name} belongs to pool/GP requests; pass kind='pool' or 'gp'")
        checked = enc.prepare_arrays(arrays)
        default_tasks = enc.default_n_tasks(checked)
    elif wire_kind is Kind.POOL:
        checked, default_tasks = enc.prepare_pool_arrays(arrays)
    else:
        checked, default_tasks = enc.prepare_gp_arrays(arrays)
    params = enc.make_params(
        objective=objective,
        noise_var=noise_var,
        prior_var=prior_var,
        normalize=normalize,
        batch_size=batch_size,
        seed=seed,
        n_tasks=default_tasks if n_tasks is None else n_tasks,
        temperature=temperature,
        max_proxies=max_proxies,
        kernel=kernel,
        state_lengthscale=state_lengthscale,
        task_lengthscale=task_lengthscale,
    )
    out: dict[str, np.ndarray] = {}
    for name, array in checked.items():
        wire = enc.spec(name).dtype.numpy
        out[name] = np.ascontiguousarray(array, dtype=wire) if array.dtype != wire else array
    if wire_kind is not Kind.RANK:
        out["kind"] = np.array(kind)
    out["objective"] = np.array(params.objective.wire_name)
    if noise_var is not None:
        out["noise_var"] = np.array(params.noise_var, dtype=np.float64)
    if prior_var is not None:
        out["prior_var"] = np.array(params.prior_var, dtype=np.float64)
    if wire_kind is not Kind.GP:
        out["normalize"] = np.array(params.normalize, dtype=np.bool_)
    out["batch_size"] = np.array(params.batch_size, dtype=np.int64)
    out["seed"] = np.array(params.seed, dtype=np.int64 if params.seed < 1 << 63 else np.uint64)
    if wire_kind is Kind.RANK or n_tasks is not None:
        out["n_tasks"] = np.array(params.n_tasks, dtype=np.int64)
    if wire_kind is not Kind.RANK:
        if temperature is not None:
            out["temperature"] = np.array(params.temperature, dtype=np.float64)
        out["max_proxies"] = np.array(params.max_proxies, dtype=np.int64)
    if wire_kind is Kind.GP:
        out["kernel"] = np.array(params.kernel.wire_name)
        if state_lengthscale is not None:
            out["state_lengthscale"] = np.array(params.state_lengthscale, dtype=np.float64)
        if task_lengthscale is not None:
            out["task_lengthscale"] = np.array(params.task_lengthscale, dtype=np.float64)
    np.savez(path, **out)  # type: ignore[arg-type]  # numpy stubs mistype **kwds


def load_request(path: str | PathLike[str]) -> dict[str, Any]:
    """Read a request npz file into keyword arguments for the matching client method.

    Parameters
    ----------
    path : str or path-like
        A file written by :func:`save_request` (or by any tool following the same keys).

    Returns
    -------
    dict
        Arrays by field name and the scalar parameters as Python values. For a ``rank``
        request (no ``kind`` key) ``client.rank(**load_request(path))`` sends the stored
        request; pool and GP requests carry ``"kind"``: pop it and call
        :meth:`Client.rank_pool` or :meth:`Client.rank_gp` with the rest.

    Raises
    ------
    ValueError
        If the file holds an unknown key.
    """
    fields: dict[str, Any] = {}
    with np.load(path, allow_pickle=False) as data:
        for key in data.files:
            value = data[key]
            if key in enc.ALL_ARRAY_NAMES:
                fields[key] = value
            elif key in ("kind", "objective", "kernel"):
                fields[key] = str(value[()])
            elif key in _FLOATS:
                fields[key] = float(value[()])
            elif key == "normalize":
                fields[key] = bool(value[()])
            elif key in _INTS:
                fields[key] = int(value[()])
            else:
                known = ", ".join((*enc.ALL_ARRAY_NAMES, *_SCALARS))
                raise ValueError(f"{path}: unknown key {key!r}; known keys are {known}")
    if fields.get("kind") == "rank":
        del fields["kind"]
    return fields
