"""Thin file I/O shared by every format: atomic writes and YAML loading with named errors."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import yaml

from kcapture.errors import FormatError


def atomic_write(path: str | os.PathLike, write: Callable[[IO], None], binary: bool = False) -> None:
    """Write a file through a temporary file in the same folder, then rename it into place.

    `write(f)` fills the open temporary file. On any error the target is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write(path, lambda f: f.write(text))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    atomic_write(path, lambda f: f.write(data), binary=True)


def write_yaml(path: str | os.PathLike, data: Any) -> None:
    """Write `data` as block-style YAML atomically."""
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def load_yaml_mapping(path: str | os.PathLike) -> dict:
    """Read a YAML file whose top level must be a mapping; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise FormatError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from e
    except UnicodeDecodeError as e:
        raise FormatError(f"{path}: not a UTF-8 text file") from e
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


class Keys:
    """Checked access to one YAML mapping; every error names `<where>.<key>`.

    >>> k = Keys({"a": 1}, "rig.yaml: fusion")
    >>> k.number("a")
    1.0
    """

    def __init__(self, data: Any, where: str, allowed: set[str] | None = None):
        label = where.rstrip(":")
        if not isinstance(data, dict):
            raise FormatError(f"{label}: expected a mapping, got {type(data).__name__}")
        self.data = data
        self.where = where
        if allowed is not None:
            unknown = sorted(set(map(str, data)) - allowed)
            if unknown:
                raise FormatError(f"{label}: unknown key(s) {', '.join(unknown)}")

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if not self.where.endswith(":") else f"{self.where} {key}"

    def error(self, key: str, message: str) -> FormatError:
        return FormatError(f"{self.path(key)}: {message}")

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def get(self, key: str, default: Any = None) -> Any:
        return self.data.get(key, default)

    def require(self, key: str) -> Any:
        if key not in self.data or self.data[key] is None:
            raise FormatError(f"{self.path(key)}: missing")
        return self.data[key]

    def number(self, key: str, default: float | None = None, positive: bool = False) -> float:
        if default is not None and not self.has(key):
            return float(default)
        value = self.require(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number, got {value!r}")
        if positive and not value > 0:
            raise self.error(key, f"expected a positive number, got {value!r}")
        return float(value)

    def integer(self, key: str, default: int | None = None, minimum: int | None = None) -> int:
        if default is not None and not self.has(key):
            return int(default)
        value = self.require(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"expected an integer >= {minimum}, got {value}")
        return value

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] = ()) -> str:
        if default is not None and not self.has(key):
            return default
        value = self.require(key)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {value!r}")
        if choices and value not in choices:
            raise self.error(key, f"expected one of {', '.join(choices)}, got {value!r}")
        return value

    def boolean(self, key: str, default: bool) -> bool:
        if not self.has(key):
            return default
        value = self.data[key]
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {value!r}")
        return value

    def sub(self, key: str, allowed: set[str] | None = None) -> Keys:
        return Keys(self.require(key), self.path(key), allowed)
