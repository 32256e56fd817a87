"""Validated frozen dataclasses: allowed ranges and choices declared on the fields.

``num(default, lo, hi, lo_open=..., hi_open=..., integer=..., finite=..., optional=...)``,
``flag(default)``, ``choice(default, *choices)`` and ``seq(default, lo, hi, integer=...,
length=..., nonempty=..., ascending=..., choices=...)`` (a tuple whose items are such
numbers, or ``choices``) declare a field's allowed values in its
metadata (``default`` may be ``dataclasses.MISSING``: a required field); a dataclass
deriving from :class:`Checked` checks every such field after ``__init__`` (``ValueError``
naming ``Class.field=value`` and what is allowed) and then calls its own ``_check`` for
cross-field rules. Every configuration dataclass of the project uses this one mechanism
(``amber_env.config``, the training configs, the tracker options, the network, solver and
data configs of ``amber_loc`` and ``agents.config.TrainConfig``).

Plain function and constructor arguments are checked by the same rules:
``check_int(name, value, lo, hi, optional=..., what=...)`` (an int, never a bool, in the
inclusive range ``[lo, hi]``; ``None`` too with ``optional``) raises ``ValueError`` such as
``workers=0 must be an integer >= 1 (processes that run the episodes)`` and
``check_flag(name, value, what=..., error=...)`` refuses anything but a bool (``ValueError``
unless ``error`` names another exception class, e.g. ``TypeError``); both return the value.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Any, Literal, overload

__all__ = ["num", "flag", "choice", "seq", "Checked", "check_field", "check_int", "check_flag"]


def num(default: Any, lo: float | None = None,
        hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False,
        integer: bool = False, finite: bool = False, optional: bool = False) -> Any:
    """A numeric field with an inclusive (or left- / right-open) allowed range; ``integer``:
    ints only (no bools); ``finite``: no infinity (otherwise ``inf`` passes a range without
    ``hi``); ``optional``: ``None`` is allowed too (a switched-off setting)."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open,
                                            "hi_open": hi_open, "integer": integer,
                                            "finite": finite, "optional": optional})


def flag(default: bool) -> Any:
    """A field that must be a bool (not 0 / 1, not a string such as ``"yes"``)."""
    return field(default=default, metadata={"flag": True})


def choice(default: str, *choices: str) -> Any:
    """A string field that must be one of ``choices``."""
    return field(default=default, metadata={"choices": choices})


def seq(default: tuple, lo: float | None = None, hi: float | None = None, *,
        integer: bool = False, length: int | None = None, nonempty: bool = True,
        ascending: bool = False, choices: tuple | None = None) -> Any:
    """A tuple field: every item a finite number in ``[lo, hi]`` (ints only with
    ``integer``; no bools) or, with ``choices``, one of them; ``length`` items exactly (else
    any number, at least one with ``nonempty``); ``ascending``: items non-decreasing."""
    rule = {"lo": lo, "hi": hi, "integer": integer, "length": length, "nonempty": nonempty,
            "ascending": ascending, "choices": choices}
    return field(default=default, metadata={"seq": rule})


def _seq_item_ok(v: Any, rule: dict[str, Any]) -> bool:
    if rule["choices"] is not None:
        return v in rule["choices"]
    meta = {"lo": rule["lo"], "hi": rule["hi"], "lo_open": False, "hi_open": False,
            "integer": rule["integer"], "finite": True}
    return _num_ok(v, meta) and not _out_of_range(v, meta)


def _seq_rule_text(rule: dict[str, Any]) -> str:
    """``a tuple of 2 integers in [1, 16], ascending``-style words for an error."""
    n = rule["length"]
    if n is not None:
        head = f"a tuple of {n} "
    else:
        head = "a non-empty tuple of " if rule["nonempty"] else "a tuple of "
    if rule["choices"] is not None:
        items = f"items of {list(rule['choices'])}"
    else:
        lo = "-inf" if rule["lo"] is None else rule["lo"]
        hi = "inf" if rule["hi"] is None else rule["hi"]
        items = f"{'integers' if rule['integer'] else 'numbers'} in [{lo}, {hi}]"
    return head + items + (", ascending" if rule["ascending"] else "")


def _check_seq(owner: str, name: str, value: Any, rule: dict[str, Any]) -> None:
    ok = isinstance(value, tuple) and all(_seq_item_ok(v, rule) for v in value)
    if ok:
        n = rule["length"]
        ok = len(value) == n if n is not None else bool(value) or not rule["nonempty"]
    if ok and rule["ascending"]:
        ok = all(a <= b for a, b in zip(value, value[1:]))
    if not ok:
        raise ValueError(f"{owner}.{name}={value!r} is not allowed; allowed "
                         f"{_seq_rule_text(rule)}")


class Checked:
    """Validates numeric ranges and string choices declared in field metadata."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            check_field(type(self).__name__, f, getattr(self, f.name))
        self._check()

    def _check(self) -> None:
        """Cross-field checks of a section; overridden where needed."""


def _num_ok(value: Any, meta: Any) -> bool:
    """``value`` is of ``num``'s kind: an int (``integer``) or a number, never a bool."""
    kind = int if meta.get("integer") else (int, float)
    return not isinstance(value, bool) and isinstance(value, kind)


def _out_of_range(value: Any, meta: Any) -> bool:
    """A number outside ``num``'s range (``lo`` / ``hi``, open or closed) or not finite where
    that is refused (``inf`` passes a range without ``hi`` unless ``finite``)."""
    lo, hi = meta["lo"], meta["hi"]
    # ints are finite (and math.isfinite overflows on ints beyond the float range)
    nonfinite = isinstance(value, float) and not math.isfinite(value)
    bad = nonfinite and (value != math.inf or meta.get("finite", False))
    bad |= lo is not None and (value <= lo if meta["lo_open"] else value < lo)
    bad |= hi is not None and (value >= hi if meta.get("hi_open", False) else value > hi)
    return bool(bad)


def check_field(owner: str, f: dataclasses.Field, value: Any) -> None:
    """Raise ``ValueError`` when ``value`` breaks the rules in ``f``'s metadata."""
    meta = f.metadata
    if "seq" in meta:
        _check_seq(owner, f.name, value, meta["seq"])
        return
    if "choices" in meta and value not in meta["choices"]:
        raise ValueError(f"{owner}.{f.name}={value!r} is not allowed; choose one of "
                         f"{list(meta['choices'])}")
    if meta.get("flag") and not isinstance(value, bool):
        raise ValueError(f"{owner}.{f.name}={value!r} must be a bool (true or false)")
    if "lo" not in meta or (value is None and meta.get("optional")):
        return
    if not _num_ok(value, meta):
        none = "None or " if meta.get("optional") else ""
        raise ValueError(f"{owner}.{f.name}={value!r} must be {none}"
                         f"{'an integer' if meta.get('integer') else 'a number'}")
    lo, hi, hi_open = meta["lo"], meta["hi"], meta.get("hi_open", False)
    if _out_of_range(value, meta):
        left = "(" if meta["lo_open"] else "["
        right = "inf)" if hi is None and meta.get("finite") else \
            f"{hi if hi is not None else 'inf'}{')' if hi_open else ']'}"
        none = "None or " if meta.get("optional") else ""
        raise ValueError(f"{owner}.{f.name}={value!r} is out of range; allowed {none}{left}"
                         f"{lo if lo is not None else '-inf'}, {right}")


def _int_range_text(lo: int | None, hi: int | None) -> str:
    """`` in [lo, hi]`` / `` >= lo`` / `` <= hi`` / nothing, for :func:`check_int`'s error."""
    if lo is not None and hi is not None:
        return f" in [{lo}, {hi}]"
    if lo is not None:
        return f" >= {lo}"
    return "" if hi is None else f" <= {hi}"


@overload
def check_int(name: str, value: Any, lo: int | None = None, hi: int | None = None, *,
              optional: Literal[False] = False, what: str = "") -> int: ...
@overload
def check_int(name: str, value: Any, lo: int | None = None, hi: int | None = None, *,
              optional: bool, what: str = "") -> int | None: ...
def check_int(name: str, value: Any, lo: int | None = None, hi: int | None = None, *,
              optional: bool = False, what: str = "") -> int | None:
    """``value`` when it is an int (not a bool) in ``[lo, hi]`` (a missing bound: unbounded
    that side) or, with ``optional``, ``None``; else ``ValueError`` naming ``name``, the value
    and what is allowed, ``what`` (the argument's meaning) in parentheses."""
    if value is None and optional:
        return None
    meta = {"lo": lo, "hi": hi, "lo_open": False, "integer": True}
    if not _num_ok(value, meta) or _out_of_range(value, meta):
        none = "None or " if optional else ""
        note = f" ({what})" if what else ""
        raise ValueError(f"{name}={value!r} must be {none}an integer"
                         f"{_int_range_text(lo, hi)}{note}")
    return value


def check_flag(name: str, value: Any, what: str = "", *,
               error: type[Exception] = ValueError) -> bool:
    """``value`` when it is a bool (not 0 / 1, not ``"yes"``); else ``error`` (default
    ``ValueError``) naming ``name`` and the value, ``what`` in parentheses."""
    if not isinstance(value, bool):
        note = f" ({what})" if what else ""
        raise error(f"{name}={value!r} must be a bool (True or False){note}")
    return value
