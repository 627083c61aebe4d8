"""Reading and validating TOML configuration files (rig, hand model).

Every failure raises `ConfigError` naming the file, the dotted field and what was
expected, so a user can fix the file without reading the code.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or has a malformed field."""

    def __init__(self, path: str | Path, field: str, expected: str, got: Any = None):
        self.path = str(path)
        self.field = field
        self.expected = expected
        got_txt = "" if got is None else f", got {got!r}"
        where = f"{self.path}: field '{field}'" if field else self.path
        super().__init__(f"{where}: expected {expected}{got_txt}")


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error becomes a ConfigError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "", "an existing TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "", f"valid TOML ({exc})") from None


@dataclass(frozen=True)
class Fields:
    """Typed access to one table of a parsed TOML file, with errors that name the field.

    `prefix` is the dotted path of the table (`camera[1]`, `finger.index`).
    """

    path: str
    table: dict[str, Any]
    prefix: str = ""

    def _name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, expected: str, got: Any = None) -> ConfigError:
        return ConfigError(self.path, self._name(key), expected, got)

    def has(self, key: str) -> bool:
        return key in self.table

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.table:
            if default is ...:
                raise self.error(key, "a value (field is missing)")
            return default
        return self.table[key]

    def sub(self, key: str) -> Fields:
        value = self.raw(key)
        if not isinstance(value, dict):
            raise self.error(key, "a table", value)
        return Fields(self.path, value, self._name(key))

    def subs(self, key: str) -> list[Fields]:
        """An array of tables (`[[camera]]`)."""
        value = self.raw(key)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, "an array of tables", value)
        return [Fields(self.path, v, f"{self._name(key)}[{i}]") for i, v in enumerate(value)]

    def string(self, key: str, default: Any = ...) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str) or not value:
            raise self.error(key, "a non-empty string", value)
        return value

    def integer(self, key: str, default: Any = ..., minimum: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, "an integer", value)
        if minimum is not None and value < minimum:
            raise self.error(key, f"an integer >= {minimum}", value)
        return value

    def number(
        self,
        key: str,
        default: Any = ...,
        minimum: float | None = None,
        maximum: float | None = None,
        positive: bool = False,
    ) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, "a number", value)
        value = float(value)
        if not np.isfinite(value):
            raise self.error(key, "a finite number", value)
        if positive and value <= 0:
            raise self.error(key, "a number > 0", value)
        if minimum is not None and value < minimum:
            raise self.error(key, f"a number >= {minimum}", value)
        if maximum is not None and value > maximum:
            raise self.error(key, f"a number <= {maximum}", value)
        return value

    def array(self, key: str, shape: tuple[int, ...] | None = None, default: Any = ...,
              lengths: tuple[int, ...] | None = None) -> np.ndarray:
        """A numeric array; `shape` fixes it exactly, `lengths` allows 1-D sizes."""
        value = self.raw(key, default)
        what = (
            f"an array of numbers of shape {shape}" if shape is not None
            else f"a list of {' or '.join(map(str, lengths))} numbers" if lengths
            else "an array of numbers"
        )
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(key, what, value) from None
        if shape is not None and arr.shape != shape:
            raise self.error(key, what, f"shape {arr.shape}")
        if lengths is not None and (arr.ndim != 1 or arr.shape[0] not in lengths):
            raise self.error(key, what, f"shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise self.error(key, "finite numbers", value)
        return arr

    def limits(self, key: str) -> tuple[float, float]:
        """A `[low, high]` pair with low <= high."""
        arr = self.array(key, shape=(2,))
        if arr[0] > arr[1]:
            raise self.error(key, "[low, high] with low <= high", arr.tolist())
        return float(arr[0]), float(arr[1])
