"""Turn parsed YAML into frozen dataclasses, checking every key and bound.

The dataclasses in :mod:`vcmd.config` (and the option classes of drivers)
*are* the schema: field types say what is accepted, ``bounds(...)`` metadata
says the range, defaults say what is optional. One generic builder walks the
YAML against them, so a new key costs one line and gets the same checks
(unknown keys rejected with a suggestion, types, bounds, line numbers) as
every other key. This is Klipper's "name the section and the option" rule
applied mechanically.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import collections.abc
import re
import types
import typing
from dataclasses import MISSING, field
from typing import Any, Literal, Mapping

import yaml

from .errors import ConfigError


def bounds(*, gt: float | None = None, ge: float | None = None, lt: float | None = None,
           le: float | None = None, doc: str = "", default: Any = MISSING,
           default_factory: Any = MISSING) -> Any:
    """A dataclass field with numeric bounds (and a one-line doc for ``vcmd check``)."""
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "doc": doc}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


class LineMap:
    """Where each key path sits in the YAML text, for error messages."""

    def __init__(self, file: str | None, node: yaml.Node | None):
        self.file = file
        self.lines: dict[tuple, int] = {}
        self.key_lines: dict[tuple, int] = {}
        if node is not None:
            self._walk(node, ())

    def _walk(self, node: yaml.Node, path: tuple) -> None:
        self.lines[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for key_node, value_node in node.value:
                key = key_node.value
                if path + (key,) in self.key_lines:
                    raise ConfigError("key given twice (the second would silently win)", path=dotted(path + (key,)),
                                      file=self.file, line=key_node.start_mark.line + 1)
                self.key_lines[path + (key,)] = key_node.start_mark.line + 1
                self._walk(value_node, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            for index, item in enumerate(node.value):
                self._walk(item, path + (index,))

    def line(self, path: tuple, *, key: bool = False) -> int | None:
        while path:
            found = (self.key_lines if key else self.lines).get(path)
            if found:
                return found
            path = path[:-1]
        return self.lines.get(())

    def error(self, path: tuple, message: str, *, key: bool = False) -> ConfigError:
        return ConfigError(message, path=dotted(path), file=self.file, line=self.line(path, key=key))


def dotted(path: tuple) -> str:
    out = ""
    for part in path:
        text = str(part)
        if not text.isprintable():
            text = repr(text)          # a key with a newline must not break the one-line error
        out += f"[{part}]" if isinstance(part, int) else (("." if out else "") + text)
    return out


#: the largest config accepted. A real one is a few kB (the shipped ones are under 5 kB); the
#: limit keeps a wrong file (a recording, a core dump) from taking the loader minutes.
MAX_CONFIG_BYTES = 1024 * 1024
#: the deepest nesting of mappings and lists accepted. A real config nests 5 deep; PyYAML's
#: composer and constructor recurse once per level, and past ~300 levels that ends in a
#: RecursionError whose traceback is 3 000 lines.
MAX_CONFIG_DEPTH = 64

# The C loader (libyaml) parses ~10x faster than the pure-Python one; both produce the same
# nodes, with the same marks, so line numbers and the duplicate-key check are the same.
_BASE_LOADER: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

#: A float written with an exponent but without a dot or a sign in it (``1e9``, ``1.0e9``,
#: ``2e-3``, ``-5E4``): YAML 1.1, which PyYAML implements, needs ``1.0e+9`` and reads these as
#: strings, so ``rate_hz: 1e9`` was "must be a number, got '1e9'" (wrong: it is a number, and
#: an out-of-range one). YAML 1.2, JSON and Python all read them as numbers; the forms YAML 1.1
#: already reads (``1.5``, ``.5``, ``1.0e+9``) are resolved before this one is tried.
FLOAT_EXPONENT = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$")


def _with_exponent_floats(base: type) -> type:
    """A subclass of ``base`` that also resolves :data:`FLOAT_EXPONENT`; ``base`` is untouched
    (``add_implicit_resolver`` copies the resolver table into the subclass on first use)."""
    cls = type(f"Vcmd{base.__name__}", (base,), {})
    cls.add_implicit_resolver("tag:yaml.org,2002:float", FLOAT_EXPONENT, list("-+0123456789."))
    return cls


#: the loaders :func:`load_yaml` uses: the C one first where it is installed
LOADERS: dict[str, type] = {"python": _with_exponent_floats(yaml.SafeLoader)}
if _BASE_LOADER is not yaml.SafeLoader:
    LOADERS["c"] = _with_exponent_floats(_BASE_LOADER)
DEFAULT_LOADER = "c" if "c" in LOADERS else "python"


def load_yaml(text: str, file: str | None = None, *, loader: str | None = None) -> tuple[Any, LineMap]:
    """Parse YAML with a safe loader only, keeping line numbers.

    Bounded before anything recursive runs: at most :data:`MAX_CONFIG_BYTES`, no aliases
    (they can expand exponentially), at most :data:`MAX_CONFIG_DEPTH` levels of nesting. The
    event stream is checked first (the parser keeps its own stack, it does not recurse);
    then the text is composed once, and constructed from that same node.
    ``loader`` picks ``"c"`` or ``"python"`` (for the tests); default: C where installed.
    """
    if len(text) > MAX_CONFIG_BYTES:
        raise ConfigError(f"larger than {MAX_CONFIG_BYTES / 2**20:g} MiB ({len(text)} characters): "
                          "not a vcmd config", file=file)
    cls = LOADERS[loader or DEFAULT_LOADER]
    try:
        events = cls(text)
        try:
            depth = 0
            while events.check_event():
                event = events.get_event()
                if isinstance(event, yaml.AliasEvent):
                    # aliases can recurse or expand exponentially; a config never needs them
                    raise ConfigError("YAML aliases (*name) are not accepted in a vcmd config", file=file,
                                      line=event.start_mark.line + 1)
                if isinstance(event, yaml.CollectionStartEvent):
                    depth += 1
                    if depth > MAX_CONFIG_DEPTH:
                        raise ConfigError(f"nested more than {MAX_CONFIG_DEPTH} levels deep: not a vcmd "
                                          "config", file=file, line=event.start_mark.line + 1)
                elif isinstance(event, yaml.CollectionEndEvent):
                    depth -= 1
        finally:
            events.dispose()
        composer = cls(text)
        try:
            node = composer.get_single_node()
            data = composer.construct_document(node) if node is not None else None
        finally:
            composer.dispose()
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"not valid YAML: {problem}", file=file,
                          line=(mark.line + 1) if mark else None) from err
    return data, LineMap(file, node)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "a whole number"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple and typing.get_args(tp)[-1:] == (Ellipsis,):
        return "a list"
    if origin is tuple:
        return f"a list of {len(typing.get_args(tp))} numbers"
    if dataclasses.is_dataclass(tp) or origin in (dict, Mapping, collections.abc.Mapping):
        return "a mapping"
    return str(tp)


def build(cls: type, data: Any, lines: LineMap, path: tuple = ()) -> Any:
    """Build dataclass ``cls`` from ``data``; every problem is a one-line ConfigError."""
    return _convert(cls, data, lines, path)


def _check_bounds(value: float, meta: Mapping, lines: LineMap, path: tuple) -> None:
    if meta.get("gt") is not None and not value > meta["gt"]:
        raise lines.error(path, f"must be > {meta['gt']:g} (got {value:g})")
    if meta.get("ge") is not None and not value >= meta["ge"]:
        raise lines.error(path, f"must be >= {meta['ge']:g} (got {value:g})")
    if meta.get("lt") is not None and not value < meta["lt"]:
        raise lines.error(path, f"must be < {meta['lt']:g} (got {value:g})")
    if meta.get("le") is not None and not value <= meta["le"]:
        raise lines.error(path, f"must be <= {meta['le']:g} (got {value:g})")


def _convert(tp: Any, data: Any, lines: LineMap, path: tuple, meta: Mapping | None = None) -> Any:
    meta = meta or {}
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if data is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if inner[0] is bool and type(None) in args and not isinstance(data, bool):
            raise lines.error(path, f"must be true, false or null (the default), got {_describe(data)}")
        return _convert(inner[0], data, lines, path, meta)
    if dataclasses.is_dataclass(tp):
        return _build_dataclass(tp, data, lines, path)
    if origin in (dict, Mapping, collections.abc.Mapping):
        if not isinstance(data, dict):
            raise lines.error(path, f"must be {_type_name(tp)}, got {_describe(data)}")
        key_type, value_type = args
        out = {}
        for key, value in data.items():
            if not isinstance(key, str) or not key:
                raise lines.error(path + (key,), "keys here must be non-empty names", key=True)
            out[key] = _convert(value_type, value, lines, path + (key,))
        return types.MappingProxyType(out)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        # a list of any length, each item checked against the one item type (fault injection)
        if not isinstance(data, list):
            raise lines.error(path, f"must be a list, got {_describe(data)}")
        return tuple(_convert(args[0], v, lines, path + (i,), meta) for i, v in enumerate(data))
    if origin is tuple:
        if not isinstance(data, list) or len(data) != len(args):
            raise lines.error(path, f"must be {_type_name(tp)}, got {_describe(data)}")
        return tuple(_convert(a, v, lines, path + (i,), meta) for i, (a, v) in enumerate(zip(args, data)))
    if origin is Literal:
        if data not in args:
            close = difflib.get_close_matches(str(data), [str(a) for a in args], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise lines.error(path, f"must be {_type_name(tp)}, got {data!r}{hint}")
        return data
    if tp is bool:
        if not isinstance(data, bool):
            raise lines.error(path, f"must be true or false, got {_describe(data)}")
        return data
    if tp is float:
        if isinstance(data, bool) or not isinstance(data, (int, float)):
            raise lines.error(path, f"must be a number in SI units, got {_describe(data)}")
        value = float(data)
        if not math.isfinite(value):
            raise lines.error(path, f"must be finite, got {data!r}")
        _check_bounds(value, meta, lines, path)
        return value
    if tp is int:
        if isinstance(data, bool) or not isinstance(data, int):
            raise lines.error(path, f"must be a whole number, got {_describe(data)}")
        _check_bounds(data, meta, lines, path)
        return data
    if tp is str:
        if not isinstance(data, str) or not data:
            raise lines.error(path, f"must be a non-empty string, got {_describe(data)}")
        return data
    if tp is Any:
        return data
    raise TypeError(f"schema type {tp!r} at {dotted(path)} is not supported")  # a bug in vcmd


def _describe(data: Any) -> str:
    if data is None:
        return "nothing"
    if isinstance(data, bool):
        return str(data).lower()
    if isinstance(data, dict):
        return "a mapping"
    if isinstance(data, list):
        return f"a list of {len(data)}"
    return repr(data)


def _build_dataclass(cls: type, data: Any, lines: LineMap, path: tuple) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise lines.error(path, f"must be a mapping of keys, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not f.name.startswith("_")}
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            known = ", ".join(fields)
            raise lines.error(path + (key,), f"unknown key{hint}; known keys here: {known}", key=True)
    values = {}
    for name, f in fields.items():
        if name in data:
            values[name] = _convert(hints[name], data[name], lines, path + (name,), f.metadata)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise lines.error(path + (name,), f"missing required key ({_type_name(hints[name])})")
    obj = cls(**values)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ConfigError as err:
            sub = tuple(err.path.split(".")) if err.path else ()
            raise lines.error(path + sub, err.message) from None
    return obj


def describe_schema(cls: type) -> dict:
    """The keys, types, bounds and docs of a schema class (for ``vcmd check --schema``)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        entry = {"type": _type_name(hints[f.name])}
        if f.default is not MISSING:
            entry["default"] = f.default
        for k in ("gt", "ge", "lt", "le", "doc"):
            if f.metadata.get(k) not in (None, ""):
                entry[k] = f.metadata[k]
        out[f.name] = entry
    return out
