"""The one typed error of the wire contract."""
from __future__ import annotations

# Reasons are the label of the rejection counter; keep the set small and stable.
REASONS = (
    "malformed",  # not msgpack, not a map, bad array encoding
    "version",  # unknown major version
    "schema",  # missing/extra/mistyped field
    "shape",  # inconsistent J / K_P / array shapes
    "nonfinite",  # NaN or Inf where a number is required
    "not_psd",  # covariance not symmetric positive semi-definite
    "stamp",  # capture stamp not sane (non-finite, far future, before 2000)
    "stale",  # older than the consumer's horizon
    "out_of_order",  # seq/stamp went backwards
    "key",  # key expression does not match the payload
)


class WireError(ValueError):
    """A message was rejected. ``reason`` is one of :data:`REASONS` (the counter label)."""

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown WireError reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
