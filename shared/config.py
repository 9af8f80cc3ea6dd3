"""Service configuration: one pydantic-settings model per service.

Precedence (lowest first): field defaults < environment (``HRC_<SERVICE>_<FIELD>``, as compose sets
them) < CLI flags (``--field-name``). Zenoh connection settings are shared by every service
(:class:`shared.zenoh_session.ZenohConfig`, env ``HRC_ZENOH_*``, flags ``--zenoh-*``).
"""
from __future__ import annotations

import argparse
import difflib
import json
import math
import os
import re
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from pydantic import BeforeValidator
from pydantic_settings import BaseSettings, NoDecode

S = TypeVar("S", bound=BaseSettings)


def _split_csv(value: Any) -> Any:
    if isinstance(value, str):
        value = value.strip()
        if value.startswith("["):
            return json.loads(value)
        return [x.strip() for x in value.split(",") if x.strip()]
    return value


# A list of strings that env vars and flags give comma-separated (``a,b``) or as JSON.
CsvList = typing.Annotated[list[str], NoDecode, BeforeValidator(_split_csv)]


def parse_floats(spec: str, count: int, what: str, form: str) -> list[float]:
    """Exactly ``count`` finite numbers from a setting such as ``'x y z'`` (spaces, ',' or ';' separate them);
    anything else is refused with ``what``, the value and the expected ``form``."""
    try:
        vals = [float(x) for x in re.split(r"[\s,;]+", spec.strip()) if x]
    except ValueError:
        raise ValueError(f"{what} {spec!r} is not {count} numbers {form}") from None
    if len(vals) != count:
        raise ValueError(f"{what} {spec!r} has {len(vals)} numbers, expected {count} {form}")
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{what} {spec!r} must be finite")
    return vals


def _flag(name: str, prefix: str) -> str:
    return f"--{prefix}{name.replace('_', '-')}"


def add_flags(parser: argparse.ArgumentParser, cls: type[BaseSettings], prefix: str = "") -> None:
    """One ``--flag`` per field; values are strings (lists: comma-separated) that pydantic coerces."""
    group = parser.add_argument_group(cls.__name__)
    env = str(cls.model_config.get("env_prefix") or "").upper()
    for name, field in cls.model_fields.items():
        ann = field.annotation
        origin = typing.get_origin(ann)
        where = f"env {env}{name.upper()}, " if env else ""
        help_ = ((field.description or "") + f" ({where}default: {field.default!r})").replace("%", "%%")
        if ann is bool:
            group.add_argument(_flag(name, prefix), dest=prefix + name, default=None,
                               type=lambda s: s.lower() in ("1", "true", "yes", "on"), help=help_)
        elif origin in (list, tuple):
            group.add_argument(_flag(name, prefix), dest=prefix + name, default=None,
                               type=lambda s: [x for x in s.split(",") if x], help=help_)
        else:
            group.add_argument(_flag(name, prefix), dest=prefix + name, default=None, help=help_)


def from_args(cls: type[S], ns: argparse.Namespace, prefix: str = "") -> S:
    """Build settings from env + the parsed flags that were given."""
    given: dict[str, Any] = {}
    for name in cls.model_fields:
        val = getattr(ns, prefix + name, None)
        if val is not None:
            given[name] = val
    return cls(**given)


def unknown_env_vars(cls: type[BaseSettings], environ: Mapping[str, str] | None = None) -> list[str]:
    """Environment variables in ``cls``'s namespace (its ``env_prefix``) that name none of its settings,
    each with a hint: pydantic-settings ignores them, so a misspelt ``HRC_SHIELD_ROBOT_BASE`` would run
    the shield with the default base pose without a word. Names compare case-insensitively, as the
    settings read them."""
    prefix = str(cls.model_config.get("env_prefix") or "").upper()
    if not prefix:
        return []
    known = {prefix + name.upper() for name in cls.model_fields}
    out = []
    for var in sorted(os.environ if environ is None else environ):
        up = var.upper()
        if up.startswith(prefix) and up not in known:
            close = sorted(k for k in known if k.startswith(up)) or difflib.get_close_matches(up, sorted(known), n=1)
            out.append(f"{var} (did you mean {close[0]}?)" if close else var)
    return out


def dump(settings: BaseSettings) -> str:
    """Resolved config as one JSON line for the start-up log."""
    return json.dumps(settings.model_dump(mode="json"), sort_keys=True)
