"""The validation of :mod:`swarm.wire.schema`, compiled: one Python function per message
kind, generated from the same definitions (docs/wire.md).

:func:`swarm.wire.validate` walks a kind's field objects, one method call per field and
a field name built for each; for a robot state that is about 13 us, most of what a
receiver that reads every field (the recorder's viewer, the analysis) spends on a
message.  :func:`validate_compiled` runs straight-line code made from the same field
objects: each field's checks inlined, its name a constant, short vectors unrolled.  It
accepts and refuses exactly what ``validate`` does, with the same messages (a test
compares them on valid, mutated and random messages).  A field type this module does
not know is checked by its own ``check`` method, so a new type stays correct, if slower.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from swarm.wire import schema as _s
from swarm.wire.schema import SPECS, WireError

__all__ = ["validate_compiled", "decode_compiled", "compiled_source"]


class _Gen:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.consts: dict[str, Any] = {}
        self.n = 0

    def const(self, value: Any) -> str:
        name = f"_c{len(self.consts)}"
        self.consts[name] = value
        return name

    def var(self) -> str:
        self.n += 1
        return f"v{self.n}"

    def emit(self, indent: int, text: str) -> None:
        self.lines.append("    " * indent + text)

    def raise_(self, indent: int, message: str) -> None:
        self.emit(indent, f"raise WireError({message!r})")

    # -- one value, ``x`` (a variable name), of type ``t``, named ``name`` -------------------
    def value(self, t: Any, x: str, name: str, ind: int) -> None:
        cls = t.__class__
        if cls is _s.Num:
            self.number(x, name, t.lo, t.hi, "a number", ind)
        elif cls is _s.Int:
            self.emit(ind, f"if {x}.__class__ is not int or not ({t.lo!r} <= {x} <= {t.hi!r}):")
            self.raise_(ind + 1, f"{name}: expected an integer in [{t.lo}, {t.hi}]")
        elif cls is _s.Bool:
            self.emit(ind, f"if {x} is not True and {x} is not False:")
            self.raise_(ind + 1, f"{name}: expected a bool")
        elif cls is _s.Str:
            cond = f"{x}.__class__ is not str or len({x}) > {t.maxlen!r}"
            if t.choices is not None:
                cond += f" or {x} not in {self.const(frozenset(t.choices))}"
            self.emit(ind, f"if {cond}:")
            self.raise_(ind + 1, f"{name}: expected a string"
                        + (f" in {t.choices}" if t.choices else ""))
        elif cls is _s.Vec:
            self.emit(ind, f"if ({x}.__class__ is not list and {x}.__class__ is not tuple) "
                           f"or len({x}) != {t.n}:")
            self.raise_(ind + 1, f"{name}: expected {t.n} numbers")
            if t.n <= 8:  # unrolled
                for j in range(t.n):
                    e = self.var()
                    self.emit(ind, f"{e} = {x}[{j}]")
                    self.numbers_item(e, name, t.lim, ind)
            else:
                self.emit(ind, f"_numbers({x}, {name!r}, {t.lim!r})")
        elif cls is _s.NumList:
            self.emit(ind, f"if ({x}.__class__ is not list and {x}.__class__ is not tuple) "
                           f"or len({x}) > {t.maxlen!r}:")
            self.raise_(ind + 1, f"{name}: expected a list of at most {t.maxlen} numbers")
            self.emit(ind, f"_numbers({x}, {name!r}, {t.lim!r})")
        elif cls is _s.Ids:
            self.emit(ind, f"if ({x}.__class__ is not list and {x}.__class__ is not tuple) "
                           f"or len({x}) > {t.maxlen!r}:")
            self.raise_(ind + 1, f"{name}: expected a list of ids")
            e = self.var()
            self.emit(ind, f"for {e} in {x}:")
            self.emit(ind + 1, f"if {e}.__class__ is not int or not ({t.lo!r} <= {e} <= "
                               f"{t.hi!r}):")
            self.raise_(ind + 2, f"{name}: expected ids in [{t.lo}, {t.hi}]")
        elif cls is _s.Obj:
            self.obj(t, x, name, ind)
        elif cls is _s.ObjList:
            self.emit(ind, f"if ({x}.__class__ is not list and {x}.__class__ is not tuple) "
                           f"or len({x}) > {t.maxlen!r}:")
            self.raise_(ind + 1, f"{name}: expected a list of at most {t.maxlen} maps")
            e = self.var()
            self.emit(ind, f"for {e} in {x}:")
            self.obj(t.item, e, f"{name}[]", ind + 1)
        else:  # a type this compiler does not know: its own check
            self.emit(ind, f"{self.const(t)}.check({x}, {name!r})")

    def numbers_item(self, e: str, name: str, lim: float, ind: int) -> None:
        """One element of a list of numbers (swarm.wire.schema._numbers)."""
        self.number(e, name, -lim, lim, "numbers", ind)

    def number(self, x: str, name: str, lo: float, hi: float, expected: str,
               ind: int) -> None:
        """A float or an int in [lo, hi] (a NaN fails the range too)."""
        self.emit(ind, f"c = {x}.__class__")
        self.emit(ind, "if c is float:")
        self.emit(ind + 1, f"if not ({lo!r} <= {x} <= {hi!r}):")
        self.raise_(ind + 2, f"{name}: non-finite or out of range")
        self.emit(ind, "elif c is int:")
        self.emit(ind + 1, f"if not ({lo!r} <= {x} <= {hi!r}):")
        self.raise_(ind + 2, f"{name}: out of range")
        self.emit(ind, "else:")
        self.raise_(ind + 1, f"{name}: expected {expected}")

    def obj(self, t: Any, x: str, name: str, ind: int) -> None:
        self.emit(ind, f"if {x}.__class__ is not dict:")
        self.raise_(ind + 1, f"{name or 'payload'}: expected a map")
        get = self.var()
        self.emit(ind, f"{get} = {x}.get")
        for k, ft in t._req:
            v = self.var()
            full = f"{name}.{k}" if name else k
            self.emit(ind, f"{v} = {get}({k!r}, _MISSING)")
            self.emit(ind, f"if {v} is _MISSING:")
            self.raise_(ind + 1, f"{full}: missing")
            self.value(ft, v, full, ind)
        for k, ft in t._opt:
            v = self.var()
            full = f"{name}.{k}" if name else k
            self.emit(ind, f"{v} = {get}({k!r}, _MISSING)")
            self.emit(ind, f"if {v} is not _MISSING:")
            n0 = len(self.lines)
            self.value(ft, v, full, ind + 1)
            if len(self.lines) == n0:
                self.emit(ind + 1, "pass")


def compiled_source(kind: str) -> tuple[str, dict[str, Any]]:
    """The Python source of a kind's body check, and the constants it refers to."""
    g = _Gen()
    g.emit(0, "def check(m):")
    g.obj(SPECS[kind].body, "m", "", 1)
    return "\n".join(g.lines) + "\n", g.consts


def _compile(kind: str) -> Callable[[dict], None]:
    src, consts = compiled_source(kind)
    ns: dict[str, Any] = {"WireError": WireError, "_MISSING": _s._MISSING,
                          "_numbers": _s._numbers, **consts}
    exec(compile(src, f"<swarm.wire.compiled:{kind}>", "exec"), ns)  # noqa: S102
    return ns["check"]


_CHECKS: dict[str, Callable[[dict], None]] = {}


def validate_compiled(m: Any, kind: str) -> dict:
    """:func:`swarm.wire.validate`, compiled: the same checks, the same result."""
    _s.check_header(m)
    check = _CHECKS.get(kind)
    if check is None:
        if kind not in SPECS:
            raise WireError(f"unknown kind {kind!r}")
        check = _CHECKS[kind] = _compile(kind)
    return _s.run_checks(m, kind, check)


def decode_compiled(data: bytes, kind: str, key: str | None = None) -> dict:
    """:func:`swarm.wire.decode` with the compiled validation."""
    from swarm.wire import check_key, unpack

    m = validate_compiled(unpack(data), kind)
    if key is not None:
        check_key(m, kind, key)
    return m
