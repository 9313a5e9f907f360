"""Strict reading of YAML documents into typed values, with key-path errors.

A :class:`Node` wraps one value of a parsed document together with the file it
came from and its key path, so every check can raise a
:class:`~mvtrack.errors.ConfigError` such as
``rig.yaml: cameras.cam2.K: expected 3x3, got 3x2``.

Loaders in :mod:`mvtrack.rig`, :mod:`mvtrack.body` and friends use it to turn
documents into frozen dataclasses at load time; nothing downstream reads raw
dicts.
"""

from __future__ import annotations

import math
import os
from typing import Any, Iterable, Iterator

import numpy as np
import yaml

from .errors import ConfigError

#: Tolerance on ``R.T @ R - I`` (max abs entry) for a matrix to be accepted as a
#: rotation.  YAML files written by hand carry ~6 significant digits.
ROTATION_TOL = 1e-4


def load_yaml(path: str | os.PathLike) -> "Node":
    """Read a YAML file into a :class:`Node` (errors name the file and line)."""
    name = os.path.basename(os.fspath(path))
    try:
        with open(path, "r", encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise ConfigError(os.fspath(path), "", "file not found") from None
    except OSError as exc:
        raise ConfigError(os.fspath(path), "", f"cannot read: {exc.strerror}") from None
    return parse_yaml(text, name)


def parse_yaml(text: str, source: str) -> "Node":
    """Parse YAML text; ``source`` names it in errors."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(source, "", f"malformed YAML: {where}{problem}") from None
    return Node(data, source, "")


def _shape_str(a: Any) -> str:
    """Shape of nested lists as "3x2"; "ragged (row lengths 3, 3, 2)" when uneven."""
    if not isinstance(a, (list, tuple)):
        return type(a).__name__
    if a and all(isinstance(x, (list, tuple)) for x in a):
        lens = [len(x) for x in a]
        if len(set(lens)) == 1:
            inner = _shape_str(a[0])
            return f"{len(a)}x{inner}" if inner[0].isdigit() else f"{len(a)}"
        return "ragged (row lengths " + ", ".join(str(n) for n in lens) + ")"
    return str(len(a))


class Node:
    """One value of a YAML document with its source and key path."""

    __slots__ = ("value", "source", "path")

    def __init__(self, value: Any, source: str, path: str):
        self.value = value
        self.source = source
        self.path = path

    # ---- errors -----------------------------------------------------------
    def error(self, message: str) -> ConfigError:
        return ConfigError(self.source, self.path or "(top level)", message)

    def _child_path(self, key: Any) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        key = str(key)
        if not key.isprintable():  # a newline in a key would break the one-line error
            key = repr(key)
        return f"{self.path}.{key}" if self.path else key

    # ---- containers ---------------------------------------------------------
    def is_null(self) -> bool:
        return self.value is None

    def mapping(self, required: Iterable[str] = (), optional: Iterable[str] = ()) -> "Node":
        """Check this is a mapping with exactly the allowed keys."""
        if not isinstance(self.value, dict):
            raise self.error(f"expected a mapping, got {type(self.value).__name__}")
        required = list(required)
        allowed = set(required) | set(optional)
        for key in self.value:
            if not isinstance(key, str):
                raise self.error(f"keys must be strings, got {key!r}")
            if allowed and key not in allowed:
                raise ConfigError(
                    self.source, self._child_path(key),
                    f"unknown key (allowed: {', '.join(sorted(allowed))})")
        for key in required:
            if key not in self.value:
                raise ConfigError(self.source, self._child_path(key), "missing required key")
        return self

    def keys(self) -> list[str]:
        if not isinstance(self.value, dict):
            raise self.error(f"expected a mapping, got {type(self.value).__name__}")
        return list(self.value.keys())

    def has(self, key: str) -> bool:
        return isinstance(self.value, dict) and key in self.value

    def __getitem__(self, key: str) -> "Node":
        if not isinstance(self.value, dict):
            raise self.error(f"expected a mapping, got {type(self.value).__name__}")
        if key not in self.value:
            raise ConfigError(self.source, self._child_path(key), "missing required key")
        return Node(self.value[key], self.source, self._child_path(key))

    def get(self, key: str, default: Any = None) -> "Node":
        """Child ``key``, or a node holding ``default`` when absent."""
        if isinstance(self.value, dict) and key in self.value:
            return Node(self.value[key], self.source, self._child_path(key))
        return Node(default, self.source, self._child_path(key))

    def items(self) -> Iterator[tuple[str, "Node"]]:
        self.mapping()
        for key, val in self.value.items():
            yield key, Node(val, self.source, self._child_path(key))

    def list(self, min_len: int = 0) -> list["Node"]:
        if not isinstance(self.value, (list, tuple)):
            raise self.error(f"expected a list, got {type(self.value).__name__}")
        if len(self.value) < min_len:
            raise self.error(f"expected at least {min_len} entries, got {len(self.value)}")
        return [Node(v, self.source, self._child_path(i)) for i, v in enumerate(self.value)]

    # ---- scalars ------------------------------------------------------------
    def str(self, choices: Iterable[str] | None = None) -> str:
        if not isinstance(self.value, str):
            raise self.error(f"expected a string, got {type(self.value).__name__}")
        if choices is not None:
            choices = list(choices)
            if self.value not in choices:
                raise self.error(f"expected one of {', '.join(choices)}, got {self.value!r}")
        return self.value

    def float(self, min: float | None = None, max: float | None = None,
              positive: bool = False) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(f"expected a number, got {type(v).__name__}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(f"expected a finite number, got {v}")
        if positive and v <= 0:
            raise self.error(f"expected a positive number, got {v}")
        if min is not None and v < min:
            raise self.error(f"expected >= {min}, got {v}")
        if max is not None and v > max:
            raise self.error(f"expected <= {max}, got {v}")
        return v

    def int(self, min: int | None = None, max: int | None = None) -> int:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(f"expected an integer, got {type(v).__name__}")
        if min is not None and v < min:
            raise self.error(f"expected >= {min}, got {v}")
        if max is not None and v > max:
            raise self.error(f"expected <= {max}, got {v}")
        return int(v)

    def bool(self) -> bool:
        if not isinstance(self.value, bool):
            raise self.error(f"expected true or false, got {type(self.value).__name__}")
        return self.value

    # ---- arrays -------------------------------------------------------------
    def array(self, shape: tuple[int, ...]) -> np.ndarray:
        """A finite float array of exactly ``shape`` (-1 = any length)."""
        v = self.value
        want = "x".join("N" if s < 0 else str(s) for s in shape)
        try:
            arr = np.array(v, dtype=float)
        except (TypeError, ValueError):
            if isinstance(v, (list, tuple)):
                bad = _first_non_number(v)
                if bad is not None:
                    raise self.error(f"expected numbers, got {bad!r}") from None
                raise self.error(f"expected {want}, got {_shape_str(v)}") from None
            raise self.error(f"expected {want}, got {type(v).__name__}") from None
        if isinstance(v, str) or arr.ndim != len(shape) or any(
                s >= 0 and a != s for a, s in zip(arr.shape, shape)):
            got = "x".join(str(s) for s in arr.shape) if arr.ndim else type(v).__name__
            raise self.error(f"expected {want}, got {got}")
        if _contains_bool(v):
            raise self.error("expected numbers, got a boolean")
        if not np.all(np.isfinite(arr)):
            raise self.error("expected finite numbers, got NaN or inf")
        return arr

    def vec3(self) -> np.ndarray:
        return self.array((3,))

    def rotation(self) -> np.ndarray:
        """A 3x3 proper rotation matrix (orthonormal, det +1), re-orthonormalised."""
        R = self.array((3, 3))
        return check_rotation(R, self.error)


def _first_non_number(v: Any):
    if isinstance(v, (list, tuple)):
        for x in v:
            bad = _first_non_number(x)
            if bad is not None:
                return bad
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return v
    return None


def _contains_bool(v: Any) -> bool:
    if isinstance(v, bool):
        return True
    if isinstance(v, (list, tuple)):
        return any(_contains_bool(x) for x in v)
    return False


def check_rotation(R: np.ndarray, make_error) -> np.ndarray:
    """Validate a rotation; return it re-orthonormalised (nearest rotation).

    ``make_error(message)`` builds the exception to raise.
    """
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ROTATION_TOL:
        raise make_error(f"not a rotation matrix (|R^T R - I| = {err:.3g})")
    if np.linalg.det(R) < 0:
        raise make_error("not a rotation matrix (determinant -1: a reflection)")
    from .rotations import orthonormalize
    return orthonormalize(R)
