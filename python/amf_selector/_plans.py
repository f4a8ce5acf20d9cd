"""What repeats between requests, computed once: the client's fast path.

A client in a loop sends requests of the same kind, shapes and parameters again and again, and
iceoryx2 hands it the same few shared-memory chunks. So the parts of a round trip that only
depend on those are cached here, keyed by exactly what determines them:

* :func:`params`: the checked scalar parameters, by the call's arguments (and their types).
* :class:`RequestPlans`: the section layout, the padding to zero and the complete request header
  (all but its request id) as bytes, by kind, shapes, parameters and session fields. Sending
  copies the header in one assignment and patches the id.
* :class:`MemoryViews`: writable views of the chunks iceoryx2 lends, by address and size.
* :class:`ResponseReader`: the validated structure of a ranking answer, by the bytes of its
  section table; an answer with a known table only has its values copied out.

Every cache falls back to the full encoder and decoder of :mod:`amf_selector._encoding` on a miss
or anything unusual (an error status, a table never seen), so errors read exactly as before.
Nothing here touches iceoryx2; the client hands in raw addresses.
"""

from __future__ import annotations

import ctypes
import functools
import struct
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from . import _encoding as enc
from .result import Ranking
from .wire import (
    MAX_SECTIONS,
    PAYLOAD_WORD_BYTES,
    PROTOCOL_VERSION,
    RESPONSE_MAGIC,
    Kind,
    RequestHeader,
    ResponseHeader,
    SectionEntry,
)

__all__ = [
    "MemoryViews",
    "PayloadPlan",
    "RequestPlan",
    "RequestPlans",
    "ResponseReader",
    "params",
]

#: Entries a cache holds before it starts afresh (a loop uses a handful).
CACHE_CAPACITY = 128

_REQUEST_HEADER_BYTES = ctypes.sizeof(RequestHeader)
_RESPONSE_HEADER_BYTES = ctypes.sizeof(ResponseHeader)
_ENTRY_BYTES = ctypes.sizeof(SectionEntry)
_REQUEST_ID = struct.Struct("<Q")
_REQUEST_ID_OFFSET = RequestHeader.request_id.offset
# The scalar fields of a response header, in order; checked against the ctypes mirror below.
_RESPONSE_SCALARS = struct.Struct("<IIQIIIIdddQQ")
_RESPONSE_SCALAR_FIELDS = (
    "magic",
    "protocol_version",
    "request_id",
    "status",
    "error_field",
    "mode",
    "n_sections",
    "decode_seconds",
    "compute_seconds",
    "encode_seconds",
    "payload_bytes",
    "session_id",
)
_RESPONSE_SECTIONS_OFFSET = ResponseHeader.sections.offset


def _check_response_scalars() -> None:
    """Check that the struct format above reads the fields of the ctypes header mirror."""
    offset = 0
    for name, code in zip(_RESPONSE_SCALAR_FIELDS, _RESPONSE_SCALARS.format[1:], strict=True):
        field = getattr(ResponseHeader, name)
        if field.offset != offset or field.size != struct.calcsize(code):
            raise ImportError(f"ResponseHeader.{name} moved; update amf_selector._plans")
        offset += field.size


_check_response_scalars()


# ----------------------------------------------------------------------------------------------
# Parameters


@functools.lru_cache(maxsize=CACHE_CAPACITY, typed=True)
def _cached_params(**kwargs: Any) -> enc.RankParams:
    return enc.make_params(**kwargs)


def params(**kwargs: Any) -> enc.RankParams:
    """Return :func:`amf_selector._encoding.make_params` of the keywords, cached.

    Arguments are told apart by type as well as value (``1``, ``1.0`` and ``True`` are different
    calls), so a cached result is one ``make_params`` returned for the very same inputs; errors
    are never cached. Unhashable arguments (always refused) take the uncached path, which names
    the parameter.
    """
    try:
        return _cached_params(**kwargs)
    except TypeError:
        return enc.make_params(**kwargs)


# ----------------------------------------------------------------------------------------------
# Requests


@dataclass(frozen=True, eq=False)
class PayloadPlan:
    """Everything about a request payload that its kind and shapes determine.

    Attributes
    ----------
    layout : Layout
        The section table.
    padding : tuple of (int, int, bytes)
        Byte ranges of the payload no section covers, with the zeros that go there.
    """

    layout: enc.Layout
    padding: tuple[tuple[int, int, bytes], ...]

    @property
    def n_words(self) -> int:
        """Number of ``u64`` words to loan."""
        return self.layout.n_words

    @property
    def loan_bytes(self) -> int:
        """Bytes of the loan (``n_words`` words)."""
        return self.layout.n_words * PAYLOAD_WORD_BYTES

    def zero_padding(self, payload: memoryview) -> None:
        """Zero the bytes of the loaned payload ``payload`` that no section covers."""
        for start, stop, zeros in self.padding:
            payload[start:stop] = zeros

    def views(self, payload: memoryview) -> dict[str, np.ndarray]:
        """Return fresh typed numpy views of every section of the loaned payload ``payload``."""
        return {
            section.name: np.frombuffer(
                payload,
                section.dtype.numpy,
                section.nbytes // section.dtype.itemsize,
                section.offset,
            ).reshape(section.shape)
            for section in self.layout.sections
        }


def payload_plan(layout: enc.Layout) -> PayloadPlan:
    """Build the plan of a payload laid out as ``layout`` (uncached; see :class:`RequestPlans`)."""
    padding = tuple((start, stop, bytes(stop - start)) for start, stop in enc.padding(layout))
    return PayloadPlan(layout, padding)


@dataclass(frozen=True, eq=False)
class RequestPlan:
    """A payload plan and the complete request header its parameters give.

    Attributes
    ----------
    payload : PayloadPlan
        Layout and padding.
    header : bytes
        The request header with request id 0, exactly as
        :func:`~amf_selector._encoding.write_header` fills it.
    """

    payload: PayloadPlan
    header: bytes

    def write_header(self, view: memoryview, request_id: int) -> None:
        """Fill the header at ``view`` (a loan's user header) for ``request_id``."""
        view[:] = self.header
        _REQUEST_ID.pack_into(view, _REQUEST_ID_OFFSET, request_id)


def request_plan(
    payload: PayloadPlan,
    params: enc.RankParams,
    kind: Kind,
    *,
    session_id: int = 0,
    kappa: float = 0.0,
    ranking_id: int = 0,
) -> RequestPlan:
    """Build the plan of a request (uncached; see :class:`RequestPlans`)."""
    header = RequestHeader()
    enc.write_header(
        header,
        payload.layout,
        params,
        0,
        kind,
        session_id=session_id,
        kappa=kappa,
        ranking_id=ranking_id,
    )
    return RequestPlan(payload, bytes(header))


_K = TypeVar("_K", bound=Hashable)
_V = TypeVar("_V")


class _Bounded(dict[_K, _V]):
    """A dict that starts afresh when it reaches :data:`CACHE_CAPACITY` entries."""

    def put(self, key: _K, value: _V) -> _V:
        if len(self) >= CACHE_CAPACITY:
            self.clear()
        self[key] = value
        return value


#: The arrays of a request and their shapes, as ``((name, shape), ...)`` in payload order.
Shapes = tuple[tuple[str, tuple[int, ...]], ...]


class RequestPlans:
    """Payload plans by kind and shapes; request plans also by parameters and session fields."""

    def __init__(self) -> None:
        self._payloads: _Bounded[tuple[Kind, Shapes], PayloadPlan] = _Bounded()
        self._requests: _Bounded[Hashable, RequestPlan] = _Bounded()

    def payload(self, kind: Kind, shapes: Shapes) -> PayloadPlan:
        """Return the payload plan of a request of ``kind`` carrying arrays of ``shapes``."""
        plan = self._payloads.get((kind, shapes))
        if plan is None:
            plan = payload_plan(enc.plan_layout(dict(shapes), kind))
            self._payloads.put((kind, shapes), plan)
        return plan

    def request(
        self,
        kind: Kind,
        shapes: Shapes,
        params: enc.RankParams,
        *,
        session_id: int = 0,
        kappa: float = 0.0,
        ranking_id: int = 0,
    ) -> RequestPlan:
        """Return the plan of a request of ``kind`` with arrays of ``shapes`` and ``params``."""
        key = (kind, shapes, params, session_id, kappa, ranking_id)
        plan = self._requests.get(key)
        if plan is None:
            payload = self.payload(kind, shapes)
            plan = request_plan(
                payload, params, kind, session_id=session_id, kappa=kappa, ranking_id=ranking_id
            )
            self._requests.put(key, plan)
        return plan


class MemoryViews:
    """Writable byte views of the shared-memory chunks iceoryx2 lends, made once per chunk.

    A view is only ever used for the chunk iceoryx2 has just handed out at that address with at
    least that many bytes, so it always points at mapped memory that belongs to the caller for
    the moment.
    """

    def __init__(self) -> None:
        self._views: _Bounded[tuple[int, int], memoryview] = _Bounded()
        self._sections: _Bounded[tuple[int, PayloadPlan], dict[str, np.ndarray]] = _Bounded()

    def at(self, address: int, nbytes: int) -> memoryview:
        """Return a writable byte view of ``nbytes`` bytes at ``address``."""
        view = self._views.get((address, nbytes))
        if view is None:
            raw = (ctypes.c_uint8 * nbytes).from_address(address)
            view = self._views.put((address, nbytes), memoryview(raw).cast("B"))
        return view

    def sections(self, address: int, plan: PayloadPlan) -> dict[str, np.ndarray]:
        """Return typed views of the sections of a payload planned as ``plan`` at ``address``.

        The views are kept and handed out again for the next loan of that chunk: they are for
        the client's own copies only, never for callers (who get fresh ones from
        :meth:`PayloadPlan.views`).
        """
        views = self._sections.get((address, plan))
        if views is None:
            views = plan.views(self.at(address, plan.loan_bytes))
            self._sections.put((address, plan), views)
        return views

    def request_header(self, address: int) -> memoryview:
        """Return the request header at ``address``."""
        return self.at(address, _REQUEST_HEADER_BYTES)

    def response_header(self, address: int) -> memoryview:
        """Return the response header at ``address``."""
        return self.at(address, _RESPONSE_HEADER_BYTES)

    def clear(self) -> None:
        """Forget every view (after reconnecting: the chunks are new)."""
        self._views.clear()
        self._sections.clear()


# ----------------------------------------------------------------------------------------------
# Responses


class ResponseReader:
    """Decodes answers, reusing the validated structure of ranking answers it has seen.

    Parameters
    ----------
    memory : MemoryViews
        Where the views of response chunks come from.
    """

    def __init__(self, memory: MemoryViews) -> None:
        self._memory = memory
        self._plans: _Bounded[tuple[int, int, int, bytes], enc.ResponsePlan] = _Bounded()

    def _scalars(self, header_address: int, request_id: int) -> tuple[Any, ...] | None:
        """Return the header's scalars if it is a good success answering ``request_id``."""
        head = self._memory.response_header(header_address)
        scalars = _RESPONSE_SCALARS.unpack_from(head)
        magic, version, answered, status = scalars[:4]
        if (
            magic != RESPONSE_MAGIC
            or answered != request_id
            or status != 0
            or version != PROTOCOL_VERSION
        ):
            return None
        return scalars

    def ack(self, header_address: int, *, request_id: int, round_trip: float) -> float:
        """Check the empty success answering a ``ping``; return the round trip.

        Raises
        ------
        RequestRejected, ProtocolError
            As :func:`amf_selector._encoding.decode_ack`.
        """
        if self._scalars(header_address, request_id) is not None:
            return round_trip
        header = ResponseHeader.from_address(header_address)
        return enc.decode_ack(header, 0, None, request_id=request_id, round_trip=round_trip)

    def ranking(
        self,
        header_address: int,
        payload_address: int,
        available_bytes: int,
        *,
        request_id: int,
        round_trip: float,
    ) -> Ranking:
        """Decode a ranking answer; like :func:`amf_selector._encoding.decode_response`.

        Raises
        ------
        RequestRejected, ProtocolError
            As :func:`amf_selector._encoding.decode_response`.
        """
        scalars = self._scalars(header_address, request_id)
        if scalars is None or scalars[6] > MAX_SECTIONS or scalars[10] > available_bytes:
            return enc.decode_response(
                ResponseHeader.from_address(header_address),
                payload_address,
                available_bytes,
                request_id=request_id,
                round_trip=round_trip,
            )
        mode, n_sections, decode_s, compute_s, encode_s, payload_bytes = scalars[5:11]
        head = self._memory.response_header(header_address)
        table_end = _RESPONSE_SECTIONS_OFFSET + n_sections * _ENTRY_BYTES
        key = (mode, n_sections, payload_bytes, bytes(head[_RESPONSE_SECTIONS_OFFSET:table_end]))
        plan = self._plans.get(key)
        if plan is None:
            plan = enc.response_plan(ResponseHeader.from_address(header_address))
            self._plans.put(key, plan)
        payload = self._memory.at(payload_address, available_bytes)
        return plan.read(
            bytearray(payload[:payload_bytes]),
            decode_seconds=decode_s,
            compute_seconds=compute_s,
            encode_seconds=encode_s,
            request_id=request_id,
            round_trip=round_trip,
        )

    def shard_answer(
        self,
        header_address: int,
        payload_address: int,
        available_bytes: int,
        *,
        request_id: int,
        round_trip: float,
    ) -> enc.ShardProgress | Ranking:
        """Decode the answer to a step of a sharded ranking (not cached: a few per ranking)."""
        return enc.decode_shard_answer(
            ResponseHeader.from_address(header_address),
            payload_address,
            available_bytes,
            request_id=request_id,
            round_trip=round_trip,
        )

    def session_info(
        self,
        header_address: int,
        payload_address: int,
        available_bytes: int,
        *,
        request_id: int,
        round_trip: float,
    ) -> enc.SessionInfo:
        """Decode the answer to a session request without a ranking (not cached: rare)."""
        return enc.decode_session_info(
            ResponseHeader.from_address(header_address),
            payload_address,
            available_bytes,
            request_id=request_id,
            round_trip=round_trip,
        )
