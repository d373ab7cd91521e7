"""The base of the completion configs (network sizes, losses, augmentation, training).

Frozen pydantic models, unknown keys rejected, as the stage configs; saved as plain JSON
(`to_dict`, lists for tuples) with every checkpoint and read back with `from_dict`. A mistake is
one `ValueError` whose one-line message starts with the config's name, e.g.
``FMPNetConfig: unknown keys ['depth']``, which the CLI shows as it stands.
"""

from __future__ import annotations

from typing import Any, Self

from pydantic import BaseModel, ConfigDict, ValidationError


class FrozenConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as err:
            raise ValueError(_message(type(self).__name__, err)) from None

    def replace(self, **changes: Any) -> Self:
        """A copy with `changes`, validated as a new config (pydantic's `model_copy` is not)."""
        return type(self)(**{**dict(self), **changes})

    def to_dict(self) -> dict:
        """JSON-able: nested configs as dicts, tuples as lists."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, d: dict) -> Self:
        return cls(**d)


def _message(name: str, err: ValidationError) -> str:
    """A pydantic error as one line: unknown keys first, else the first problem; a check of the
    config's own (a ValueError it raises) word for word."""
    errors = err.errors()
    unknown = sorted(str(e["loc"][-1]) for e in errors if e["type"] == "extra_forbidden")
    if unknown:
        return f"{name}: unknown keys {unknown}"
    first = errors[0]
    if first["type"] == "value_error":
        return str(first["ctx"]["error"])
    key = ".".join(str(x) for x in first["loc"])
    return f"{name}: '{key}': {first['msg']}, got {first.get('input')!r}"
