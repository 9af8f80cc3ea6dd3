"""msgpack codec for wire messages with numpy arrays (never pickle).

An array travels as a msgpack map ``{"dtype": "<f8", "shape": [13, 3], "data": <bin>}``: a numpy
dtype string (little-endian or byte-order free), the shape, and the C-order bytes. Every other field is
a plain msgpack value. See docs/wire.md.
"""
from __future__ import annotations

import math
from typing import Any, TypeVar

import msgpack
import numpy as np
import pydantic

from shared.errors import WireError

# Only plain numeric/bool dtypes travel; object dtypes (pickle) are refused on both sides.
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "|u1", "|i1", "<i4", "<i8", "<u2", "<u4", "|b1"})
ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
MAX_ARRAY_BYTES = 64 * 1024 * 1024
MAX_ARRAY_NDIM = 8  # the contract's deepest array is 4-D ([K+1, J, 3, 3]); numpy itself stops at 64


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """Array -> wire map (little-endian, C order)."""
    a = np.asarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    a = np.ascontiguousarray(a, dtype=dt)
    if a.dtype.str not in ALLOWED_DTYPES:
        raise WireError("schema", f"dtype {a.dtype.str} cannot travel")
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(m: Any) -> np.ndarray:
    """Wire map -> read-only array; any inconsistency is ``WireError('malformed')``."""
    if not isinstance(m, dict) or set(m) != ARRAY_KEYS:
        raise WireError("malformed", "array must be a map with keys dtype, shape, data")
    dtype, shape, data = m["dtype"], m["shape"], m["data"]
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise WireError("malformed", f"array dtype {dtype!r} not allowed")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_ARRAY_NDIM or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
    ):
        raise WireError("malformed", f"array shape {shape!r} invalid")
    if not isinstance(data, (bytes, bytearray)):
        raise WireError("malformed", "array data must be bin")
    dt = np.dtype(dtype)
    need = math.prod(shape) * dt.itemsize  # Python ints: a huge shape cannot wrap round to a small size
    if need != len(data) or len(data) > MAX_ARRAY_BYTES:
        raise WireError("malformed", f"array data has {len(data)} bytes, shape {shape} needs {need}")
    return np.frombuffer(bytes(data), dtype=dt).reshape(shape)


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, pydantic.BaseModel):
        return {k: _to_wire(getattr(value, k)) for k in type(value).model_fields}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _from_wire(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == ARRAY_KEYS:
            return decode_array(value)
        return {k: _from_wire(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_wire(v) for v in value]
    return value


def encode(msg: pydantic.BaseModel) -> bytes:
    """Message -> msgpack bytes."""
    return msgpack.packb(_to_wire(msg), use_bin_type=True)


M = TypeVar("M", bound=pydantic.BaseModel)
WIRE_CONTEXT = {"wire": True}  # validation context: shared.messages.WireModel checks field presence under it


def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    """msgpack bytes -> validated message of type ``cls``; raises :class:`WireError` only."""
    try:
        raw = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise WireError("malformed", f"not msgpack: {exc}") from None
    if not isinstance(raw, dict):
        raise WireError("malformed", "top level must be a map")
    try:
        data = _from_wire(raw)
    except WireError:
        raise
    except Exception as exc:  # e.g. RecursionError from a map nested a thousand deep
        raise WireError("malformed", f"cannot decode: {type(exc).__name__}") from None
    return validate(cls, data, wire=True)


def validate(cls: type[M], data: dict[str, Any], *, wire: bool = False) -> M:
    """Build ``cls`` from decoded data, mapping every failure onto a WireError reason.

    ``wire``: the data came off the wire, so types are not coerced (``"1"`` is no number, ``0`` no bool)
    and every field must be present but those a message declares optional (``WireModel.WIRE_OPTIONAL``):
    the encoder writes all of them, so a missing one is a producer that does not speak the contract."""
    try:
        if wire:
            return cls.model_validate(data, strict=True, context=WIRE_CONTEXT)
        return cls.model_validate(data)
    except WireError:
        raise
    except pydantic.ValidationError as exc:
        # Our validators raise WireError inside; pydantic wraps it. Recover its reason.
        for err in exc.errors():
            ctx_err = (err.get("ctx") or {}).get("error")
            if isinstance(ctx_err, WireError):
                raise ctx_err from None
        first = exc.errors()[0]
        reason = "nonfinite" if first.get("type") == "finite_number" else "schema"
        raise WireError(reason, str(first)[:300]) from None
    except Exception as exc:  # a validator tripping over input nobody foresaw: still a rejection, never a crash
        raise WireError("schema", f"{type(exc).__name__}: {str(exc)[:200]}") from None
