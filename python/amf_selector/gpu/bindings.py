"""The CUDA runtime calls of :class:`~amf_selector.gpu.PinnedCopy`, through torch or CuPy.

A :class:`Binding` gives the handful of runtime calls an asynchronous device-to-host copy needs:
register host memory (:class:`Registrar`), a side stream, "wait for the producer", an
asynchronous copy into host memory, events. Two exist:

* :class:`TorchBinding` (torch's own ``torch.cuda.cudart()`` for registration; streams, events
  and ``Tensor.copy_(non_blocking=True)`` for the copy): for torch tensors, and for any other
  DLPack array (a JAX array) through ``torch.from_dlpack``.
* :class:`CupyBinding` (``cupy.cuda.runtime``: ``hostRegister``, ``memcpyAsync``, streams,
  events): for JAX arrays through ``cupy.from_dlpack``. JAX exposes no copy into memory the
  caller owns (``np.asarray`` goes through a host buffer of its own, 1-2 GB/s), and DLPack hands
  the device buffer to CuPy or torch without a copy; CuPy is preferred for JAX because it is the
  light dependency (no second framework, one runtime call per copy).

Both are imported only when used: the package imports neither torch nor CuPy. Registrations are
driver-level and made ``cudaHostRegisterPortable`` (valid for every device and context), so a
segment registered through one binding serves copies through the other.
"""

from __future__ import annotations

import os
from typing import Any, Protocol

import numpy as np

from .segments import Registrar, RegistrationRefused

__all__ = [
    "Binding",
    "CupyBinding",
    "TorchBinding",
    "binding_for",
    "is_cuda_array",
    "is_torch_tensor",
]

_PORTABLE = 1  # cudaHostRegisterPortable: pinned for every CUDA context, not only the current
_KDL_CUDA = 2  # DLPack's device type of CUDA memory


class Binding(Protocol):
    """The runtime calls of an asynchronous device-to-host copy."""

    name: str
    registrar: Registrar

    def flat(self, rows: Any) -> Any:
        """``rows`` as a flat float32 device array of this binding (no copy)."""

    def side_stream(self, flat: Any) -> Any:
        """Return a non-blocking stream on ``flat``'s device, kept for reuse."""

    def after_producer(self, stream: Any, flat: Any) -> None:
        """Make ``stream`` wait (on the device) for the work that produced ``flat``."""

    def copy_to_host(self, dst: np.ndarray, src: Any, stream: Any) -> None:
        """Enqueue on ``stream`` the copy of device array ``src`` into host array ``dst``."""

    def record(self, stream: Any) -> Any:
        """Record an event on ``stream`` and return it."""

    def wait(self, event: Any) -> None:
        """Block the calling thread until ``event`` has happened."""

    def synchronize(self, stream: Any) -> None:
        """Block the calling thread until everything enqueued on ``stream`` is done."""


def is_torch_tensor(rows: Any) -> bool:
    """Whether ``rows`` is a torch tensor (without importing torch)."""
    return any(
        c.__module__.startswith("torch") and c.__name__ == "Tensor" for c in type(rows).mro()
    )


def is_cuda_array(rows: Any) -> bool:
    """Whether ``rows`` lives in CUDA device memory (a torch tensor or any DLPack array)."""
    if is_torch_tensor(rows):
        return bool(rows.is_cuda)
    device = getattr(rows, "__dlpack_device__", None)
    if device is None:
        return False
    try:
        kind, _ = device()
    except Exception:  # a sharded JAX array, for one: not one device buffer
        return False
    return int(getattr(kind, "value", kind)) == _KDL_CUDA


class TorchRegistrar:
    """``cudaHostRegister`` through torch's bindings of the CUDA runtime."""

    name = "torch.cuda.cudart"

    def __init__(self) -> None:
        import torch

        self._cudart = torch.cuda.cudart()
        self._cuda_major = (torch.version.cuda or "").split(".")[0]

    def _check(self, err: Any, call: str) -> None:
        if int(err) != 0:
            try:
                message = self._cudart.cudaGetErrorString(err)
            except Exception:  # a binding without it: the code alone still says what failed
                message = "CUDA error"
            self._clear_last_error()
            raise RegistrationRefused(f"{call}: {message} (cudaError {int(err)})")

    def _clear_last_error(self) -> None:
        """Reset the runtime's last error, or torch's next kernel-launch check reports it.

        torch's ``cudart()`` module binds no ``cudaGetLastError`` (torch 2.11); the runtime
        library torch already loaded is asked directly (``RTLD_NOLOAD``: never a second copy of
        it, whose error state would be another one). Best effort: nothing is raised here.
        """
        clear = getattr(self._cudart, "cudaGetLastError", None)
        try:
            if clear is None:
                import ctypes

                mode = os.RTLD_NOLOAD | os.RTLD_LAZY
                clear = ctypes.CDLL(f"libcudart.so.{self._cuda_major}", mode=mode).cudaGetLastError
            clear()
        except Exception:
            pass

    def register(self, ptr: int, nbytes: int) -> None:
        """Page-lock a range (portable)."""
        self._check(self._cudart.cudaHostRegister(ptr, nbytes, _PORTABLE), "cudaHostRegister")

    def unregister(self, ptr: int) -> None:
        """Undo a registration."""
        self._check(self._cudart.cudaHostUnregister(ptr), "cudaHostUnregister")


class TorchBinding:
    """Runtime calls through torch: its streams, events and ``Tensor.copy_``."""

    name = "torch"

    def __init__(self) -> None:
        import torch

        if not torch.cuda.is_available():
            raise RuntimeError(f"torch {torch.__version__} sees no CUDA device")
        self._torch = torch
        self.registrar = TorchRegistrar()
        self._streams: dict[Any, Any] = {}

    def flat(self, rows: Any) -> Any:
        """Return a flat torch view of the rows (``torch.from_dlpack`` for a foreign array)."""
        torch = self._torch
        tensor = rows if isinstance(rows, torch.Tensor) else torch.from_dlpack(rows)
        if tensor.dtype != torch.float32:
            raise TypeError(f"rows must be float32 (the wire's row type); got {tensor.dtype}")
        return tensor.contiguous().view(-1)

    def side_stream(self, flat: Any) -> Any:
        """Return the side stream of the device (torch streams are non-blocking)."""
        stream = self._streams.get(flat.device)
        if stream is None:
            stream = self._streams[flat.device] = self._torch.cuda.Stream(device=flat.device)
        return stream

    def after_producer(self, stream: Any, flat: Any) -> None:
        """Make the side stream wait for the producer's (current) stream."""
        stream.wait_stream(self._torch.cuda.current_stream(flat.device))

    def copy_to_host(self, dst: np.ndarray, src: Any, stream: Any) -> None:
        """``cudaMemcpyAsync`` into the (registered) host array."""
        with self._torch.cuda.stream(stream):
            self._torch.from_numpy(dst).copy_(src, non_blocking=True)

    def record(self, stream: Any) -> Any:
        """Record a torch event on the stream."""
        event = self._torch.cuda.Event()
        event.record(stream)
        return event

    def wait(self, event: Any) -> None:
        """``cudaEventSynchronize``."""
        event.synchronize()

    def synchronize(self, stream: Any) -> None:
        """``cudaStreamSynchronize``."""
        stream.synchronize()


class CupyRegistrar:
    """``cudaHostRegister`` through ``cupy.cuda.runtime``."""

    name = "cupy.cuda.runtime"

    def __init__(self) -> None:
        import cupy

        self._runtime = cupy.cuda.runtime

    def register(self, ptr: int, nbytes: int) -> None:
        """Page-lock a range (portable)."""
        try:
            self._runtime.hostRegister(ptr, nbytes, _PORTABLE)
        except self._runtime.CUDARuntimeError as err:
            raise RegistrationRefused(f"cudaHostRegister: {err}") from err

    def unregister(self, ptr: int) -> None:
        """Undo a registration."""
        try:
            self._runtime.hostUnregister(ptr)
        except self._runtime.CUDARuntimeError as err:
            raise RegistrationRefused(f"cudaHostUnregister: {err}") from err


class CupyBinding:
    """Runtime calls through CuPy: ``memcpyAsync`` on a CuPy stream."""

    name = "cupy"

    def __init__(self) -> None:
        import cupy

        if cupy.cuda.runtime.getDeviceCount() < 1:
            raise RuntimeError("CuPy sees no CUDA device")
        self._cupy = cupy
        self.registrar = CupyRegistrar()
        self._streams: dict[int, Any] = {}

    def flat(self, rows: Any) -> Any:
        """Return a flat CuPy view of a DLPack array (a JAX array), on its device."""
        array = self._cupy.from_dlpack(rows)
        if array.dtype != np.float32:
            raise TypeError(f"rows must be float32 (the wire's row type); got {array.dtype}")
        return array.reshape(-1)

    def side_stream(self, flat: Any) -> Any:
        """Return the side stream of the device (non-blocking)."""
        device = flat.device.id
        stream = self._streams.get(device)
        if stream is None:
            with self._cupy.cuda.Device(device):
                stream = self._streams[device] = self._cupy.cuda.Stream(non_blocking=True)
        return stream

    def after_producer(self, stream: Any, flat: Any) -> None:
        """Make the side stream wait for CuPy's current stream (DLPack made it wait for JAX)."""
        with self._cupy.cuda.Device(flat.device.id):
            stream.wait_event(self._cupy.cuda.get_current_stream().record())

    def copy_to_host(self, dst: np.ndarray, src: Any, stream: Any) -> None:
        """``cudaMemcpyAsync`` into the (registered) host array."""
        runtime = self._cupy.cuda.runtime
        with self._cupy.cuda.Device(src.device.id):
            runtime.memcpyAsync(
                dst.ctypes.data, src.data.ptr, dst.nbytes, runtime.memcpyDeviceToHost, stream.ptr
            )

    def record(self, stream: Any) -> Any:
        """Record a CuPy event on the stream."""
        return stream.record()

    def wait(self, event: Any) -> None:
        """``cudaEventSynchronize``."""
        event.synchronize()

    def synchronize(self, stream: Any) -> None:
        """``cudaStreamSynchronize``."""
        stream.synchronize()


_BINDINGS: dict[str, type] = {"torch": TorchBinding, "cupy": CupyBinding}
_made: dict[str, Binding] = {}
_failed: dict[str, str] = {}  # a binding that could not be made is not retried on every write


def _make(name: str) -> Binding:
    binding = _made.get(name)
    if binding is not None:
        return binding
    if name in _failed:
        raise RuntimeError(_failed[name])
    try:
        binding = _made[name] = _BINDINGS[name]()
    except ImportError:
        _failed[name] = f"{name} is not installed"
        raise RuntimeError(_failed[name]) from None
    except Exception as err:  # a driver or runtime that refuses to start
        _failed[name] = f"{name}: {err}"
        raise RuntimeError(_failed[name]) from err
    return binding


def binding_for(rows: Any, prefer: str | None = None) -> Binding:
    """Return the binding that copies ``rows`` (a CUDA array), made once per process.

    Parameters
    ----------
    rows : torch.Tensor or DLPack array
        A chunk on a CUDA device.
    prefer : {"torch", "cupy"}, optional
        Use this binding. Default: torch for torch tensors; CuPy, else torch, for any other
        array (a JAX array).

    Raises
    ------
    RuntimeError
        If no binding can be made, saying why (neither CuPy nor torch is installed, or the one
        installed sees no CUDA device).
    """
    if prefer is not None and prefer not in _BINDINGS:
        raise ValueError(f"binding must be one of {tuple(_BINDINGS)} or None; got {prefer!r}")
    order = [prefer] if prefer else (["torch"] if is_torch_tensor(rows) else ["cupy", "torch"])
    why = []
    for name in order:
        try:
            return _make(name)
        except RuntimeError as err:
            why.append(str(err))
    raise RuntimeError(
        "no CUDA binding for the asynchronous copy ("
        + "; ".join(why)
        + "): install CuPy (e.g. cupy-cuda13x) or torch with CUDA in this environment"
    )
