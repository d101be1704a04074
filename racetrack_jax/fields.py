"""Checked dataclass fields: the one validation layer of every configuration.

A configuration class declares a contract per field (``FIELDS``: name -> ``Number``,
``Flag``, ``Choice`` or ``Sizes``) and calls ``check_fields(self, FIELDS)`` first in its
``__post_init__``. Every field must have a contract (a new field without one is refused
at the first construction), so that a value nobody listed cannot pass unchecked: a wrong
type, NaN, an infinity, a value out of range or too large for the int32 and memory the
run will use each give one ``ValueError`` naming the class, the field and the bound.

Traced values (inside ``jit`` / ``vmap``) pass: only their caller can check them. Concrete
JAX and NumPy scalars and arrays are checked as the Python numbers they hold.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection

import jax
import numpy as np

INT32_MAX = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class Number:
    """A finite number in [low, high] (``open_low``: low itself excluded); ``whole``: an
    integer; ``optional``: None allowed."""

    low: float | None = None
    high: float | None = None
    whole: bool = False
    optional: bool = False
    open_low: bool = False

    def check(self, name: str, value) -> None:
        values = _concrete(value)
        if values is None:
            return
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(
                    f"{name} must be {'a whole number' if self.whole else 'a number'}, got {value!r}"
                )
            if self.whole and not float(v).is_integer():
                raise ValueError(f"{name} must be a whole number, got {value!r}")
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {value!r}")
            too_low = self.low is not None and (v <= self.low if self.open_low else v < self.low)
            too_high = self.high is not None and v > self.high
            if too_low or too_high:
                raise ValueError(f"{name} must lie in {self.describe()}, got {value!r}")

    def describe(self) -> str:
        low = "-inf" if self.low is None else f"{self.low:g}"
        high = "inf" if self.high is None else f"{self.high:g}"
        return f"{'(' if self.open_low or self.low is None else '['}{low}, {high}{']' if self.high is not None else ')'}"


@dataclasses.dataclass(frozen=True)
class Flag:
    """True or False, nothing else (not 0 / 1, not a string); a concrete bool array too."""

    def check(self, name: str, value) -> None:
        values = _concrete(value)
        if values is not None and not all(isinstance(v, bool) for v in values):
            raise ValueError(f"{name} must be true or false, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Text:
    """A non-empty string of at most ``longest`` characters (a map name or path)."""

    longest: int = 4096

    def check(self, name: str, value) -> None:
        if not isinstance(value, str) or not value.strip() or len(value) > self.longest:
            raise ValueError(
                f"{name} must be a non-empty string of at most {self.longest} characters, got {value!r}"
            )


@dataclasses.dataclass(frozen=True)
class Instance:
    """An instance of ``cls`` (a nested configuration, itself checked when it was made)."""

    cls: type

    def check(self, name: str, value) -> None:
        if not isinstance(value, self.cls):
            raise ValueError(f"{name} must be a {self.cls.__name__}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Choice:
    """One of ``options`` (strings; a registry's dict counts its names as they are when a
    value is checked, so that registering a strategy or learner is one entry); ``optional``:
    None allowed."""

    options: Collection[str]
    optional: bool = False

    def check(self, name: str, value) -> None:  # None where optional: skipped by check_fields
        if not isinstance(value, str) or value not in self.options:
            raise ValueError(f"{name} must be one of {tuple(self.options)}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Sizes:
    """A non-empty sequence of whole numbers in [low, high] (layer sizes)."""

    low: int = 1
    high: int = 4096

    def check(self, name: str, value) -> None:
        ok = isinstance(value, tuple | list) and len(value) > 0
        ok = ok and all(
            isinstance(n, int) and not isinstance(n, bool) and self.low <= n <= self.high for n in value
        )
        if not ok:
            raise ValueError(
                f"{name} must be a non-empty list of whole numbers in [{self.low}, {self.high}], got {value!r}"
            )


def _concrete(value) -> list | None:
    """The Python numbers a concrete value holds; None for a tracer (checked by its caller)."""
    if value is None:
        return [None]
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, jax.Array | np.ndarray | np.generic):
        array = np.asarray(value)
        if array.dtype == object or not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
            return [value]
        return [v.item() for v in array.ravel()]
    return [value]


def check_fields(obj, contracts: dict, pytree: bool = False) -> None:
    """Check every dataclass field of ``obj`` against its contract in ``contracts``.
    ``pytree``: ``obj`` is a pytree, whose leaves jax's tree utilities may fill with
    objects of their own (``jax.tree.map`` with a function returning anything): a leaf that
    is no number, array or string then passes, as a tracer does."""
    cls = type(obj).__name__
    for field in dataclasses.fields(obj):
        if pytree and field.metadata.get("pytree_node", True) and _foreign(getattr(obj, field.name)):
            continue
        contract = contracts.get(field.name)
        if contract is None:
            raise ValueError(f"{cls}.{field.name} has no contract in its FIELDS: every field is checked")
        value = getattr(obj, field.name)
        if value is None and getattr(contract, "optional", False):
            continue
        contract.check(f"{cls}.{field.name}", value)


def _foreign(value) -> bool:
    """A leaf that no configuration value is: not None, a number, an array or a string."""
    plain = bool | int | float | str | list | tuple | np.generic | np.ndarray | jax.Array
    return value is not None and not isinstance(value, plain)
