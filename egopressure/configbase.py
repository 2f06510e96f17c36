"""Base class of every typed config, and its canonical form and content hash.

Stage configs live next to their stage (`egopressure/sync/config.py`, ...) and
derive from `ConfigBase`; `egopressure.config` composes them into the pipeline
config. A field's docstring (the string literal under it) is its help text.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from pydantic import BaseModel, ConfigDict


class ConfigBase(BaseModel):
    """Frozen, strict-keys pydantic model with a canonical JSON form."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True, validate_default=True)

    def canonical_json(self) -> str:
        """Sorted-keys, compact JSON of every field (defaults included)."""
        return canonical_json(self.model_dump(mode="json"))

    def content_hash(self) -> str:
        """Stable hex digest of `canonical_json()`."""
        return content_hash(self.canonical_json())


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: equal data -> equal text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def content_hash(text: str | bytes, digest_size: int = 16) -> str:
    """Hex blake2b digest (32 hex chars by default) of `text`."""
    data = text.encode() if isinstance(text, str) else text
    return hashlib.blake2b(data, digest_size=digest_size).hexdigest()
