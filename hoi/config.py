"""Typed configs: frozen dataclasses loaded from YAML with ``key=value`` overrides.

One module for every task. A config file holds a mapping that mirrors the dataclass fields; nested
dataclasses are nested mappings. Overrides use dotted keys (``anchors.object_count=32``) and YAML
values (``views=12``, ``resolution=[256,256]``, ``renderer=pathtrace``). Unknown keys, wrong types,
values outside a ``Literal`` and values outside a field's range fail when the config is built, with
one-line messages ``<file>: <key>: <what is wrong>`` (just ``<key>: …`` for a key set by an override).

Ranges live on the field's type, so YAML, flags and ``--set`` all get them::

    instances: PositiveInt = 8
    resolution: tuple[ImageSide, ImageSide] = (512, 384)
    seed: Seed = 0
    view_redraws: Annotated[int, Range(0, 100)] = 5
    fill: Annotated[tuple[float, float], Interval(0, 1, open_lo=True, open_hi=True)] = (0.4, 0.8)
    shard: Annotated[tuple[NonNegativeInt, PositiveInt], Check(lambda s: s[0] < s[1], "I < N")] = (0, 1)

:func:`check_config` applies the same checks to a config built directly in code.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import math
import re
import textwrap
import tokenize
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

from hoi.io.atomic import atomic_write_text

__all__ = [
    "Check",
    "ConfigError",
    "Fraction",
    "ImageSide",
    "Interval",
    "NonNegativeFloat",
    "NonNegativeInt",
    "PositiveFloat",
    "PositiveInt",
    "Range",
    "Seed",
    "apply_overrides",
    "check_config",
    "config_from_dict",
    "config_to_dict",
    "describe_type",
    "field_comments",
    "field_help",
    "flag_overrides",
    "flat_dict",
    "load_config",
    "names_from",
    "read_yaml_file",
    "save_config",
    "scalar_fields",
    "split_overrides",
]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override does not fit its dataclass. ``key``: the dotted key at fault, if any."""

    key: str = ""


@dataclasses.dataclass(frozen=True)
class Check:
    """A condition on a field's value, attached with ``Annotated[T, Check(predicate, "what it needs")]``."""

    predicate: Callable[[Any], bool]
    needs: str

    def validate(self, value: Any, where: str) -> None:
        try:
            ok = bool(self.predicate(value))
        except (TypeError, ValueError, IndexError):
            ok = False
        if not ok:
            raise _fail(where, f"{value!r} is not allowed; it needs {self.needs}")


def names_from(choices: Iterable[str]) -> Check:
    """A :class:`Check` that a list field holds at least one name, each one of ``choices``."""
    allowed = sorted(set(choices))
    return Check(lambda v: bool(v) and set(v) <= set(allowed), f"one or more of {allowed}")


def _num(x: float | None) -> str:
    if x is None:
        return ""
    return str(int(x)) if isinstance(x, (int, float)) and float(x).is_integer() else f"{x:g}"


@dataclasses.dataclass(frozen=True)
class Range:
    """Closed range ``lo <= value <= hi`` (``None``: unbounded); ``open_lo``/``open_hi`` exclude the ends.

    NaN is outside every range.
    """

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False
    open_hi: bool = False
    note: str = ""  # appended to the error: what the bound protects, or what value the data supports

    def describe(self) -> str:
        lo, hi = _num(self.lo), _num(self.hi)
        if self.hi is None and self.lo is None:
            return "any number"
        if self.hi is None:
            return f"{'>' if self.open_lo else '>='} {lo}"
        if self.lo is None:
            return f"{'<' if self.open_hi else '<='} {hi}"
        return f"{'(' if self.open_lo else '['}{lo}, {hi}{')' if self.open_hi else ']'}"

    def contains(self, value: float) -> bool:
        if isinstance(value, float) and math.isnan(value):
            return False
        if self.lo is not None and (value <= self.lo if self.open_lo else value < self.lo):
            return False
        if self.hi is not None and (value >= self.hi if self.open_hi else value > self.hi):
            return False
        return True

    def validate(self, value: Any, where: str) -> None:
        if not self.contains(value):
            note = f"; {self.note}" if self.note else ""
            raise _fail(where, f"{value!r} is out of range; allowed {self.describe()}{note}")


@dataclasses.dataclass(frozen=True)
class Interval(Range):
    """A ``(lo, hi)`` pair with ``lo <= hi``, both ends inside the range."""

    def validate(self, value: Any, where: str) -> None:
        lo, hi = value
        if not (self.contains(lo) and self.contains(hi) and lo <= hi):
            bounds = self.describe()
            bounds = bounds if bounds.startswith(("<", ">")) else f"in {bounds}"
            raise _fail(where, f"{list(value)} is not an interval lo <= hi with both ends {bounds}")


PositiveInt = Annotated[int, Range(1)]
NonNegativeInt = Annotated[int, Range(0)]
PositiveFloat = Annotated[float, Range(0.0, open_lo=True)]
NonNegativeFloat = Annotated[float, Range(0.0)]
Fraction = Annotated[float, Range(0.0, 1.0)]
Seed = Annotated[int, Range(0, 2**32 - 1)]  # numpy's SeedSequence entropy per word
ImageSide = Annotated[int, Range(16, 8192)]  # pixels; 8192² RGBA float is already 1 GiB


def _fail(where: str, what: str) -> ConfigError:
    err = ConfigError(f"{where}: {what}" if where else what)
    err.key = where
    return err


# PyYAML follows YAML 1.1, where ``1e-4`` (no dot) is a string; a float field takes it as the number it means.
_FLOAT_TEXT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Annotated:
        base, *marks = get_args(tp)
        value = _coerce(base, value, where)
        for mark in marks:
            if isinstance(mark, (Range, Check)):
                mark.validate(value, where)
        return value
    if origin is Literal:
        if value not in get_args(tp):
            raise _fail(where, f"{value!r} is not one of {list(get_args(tp))}")
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where)
            except ConfigError as err:
                errors.append(str(err).removeprefix(f"{where}: "))
        if len(errors) == 1:
            raise _fail(where, errors[0] + (" (or null)" if type(None) in args else ""))
        raise _fail(where, f"{value!r} fits none of the allowed types: {'; '.join(errors)}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise _fail(where, f"expected a mapping for {tp.__name__}, got {value!r}")
        return _build(tp, value, where)
    if origin in (tuple, list):
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise _fail(where, f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise _fail(where, f"expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        item = args[0] if args else Any
        out = [_coerce(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise _fail(where, f"expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(where, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(where, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _FLOAT_TEXT.fullmatch(value.strip()):
            return float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(where, f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _fail(where, f"expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise _fail(where, f"expected a path, got {value!r}")
        if not str(value).strip():
            raise _fail(where, "an empty path is not allowed; give a file or folder name")
        return Path(value)
    return value


def _build(cls: type[T], data: dict, where: str) -> T:
    hints = get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields), key=str)
    prefix = f"{where}." if where else ""
    if len(unknown) == 1:
        raise _fail(f"{prefix}{unknown[0]}", f"unknown key; {cls.__name__} has {sorted(fields)}")
    if unknown:
        err = _fail(where, f"unknown keys {unknown}; {cls.__name__} has {sorted(fields)}")
        err.key = f"{prefix}{unknown[0]}"
        raise err
    kwargs = {name: _coerce(hints[name], value, f"{prefix}{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise _fail(where, str(err)) from err


def config_from_dict(cls: type[T], data: dict, *, source: str | Callable[[str], str] = "config") -> T:
    """Build ``cls`` from a nested mapping.

    Errors read ``<source>: <dotted key>: <what is wrong>``; ``source`` may be a function of the
    dotted key (``load_config`` names the file for keys it set and nothing for overrides).
    """
    try:
        return _build(cls, data, "")
    except ConfigError as err:
        where = source(getattr(err, "key", "")) if callable(source) else source
        if not where:
            raise
        out = ConfigError(f"{where}: {err}")
        out.key = getattr(err, "key", "")
        raise out from err.__cause__


def split_overrides(text: str | Sequence[str]) -> list[str]:
    """``a=1,b=[2,3]`` → ``["a=1", "b=[2,3]"]``: commas split only outside brackets, braces and quotes,
    and only before another ``key=`` (``names=a,b`` stays one item).

    A sequence (repeated ``--set`` flags) is split item by item and joined.
    """
    if not isinstance(text, str):
        return [part for item in text for part in split_overrides(item)]
    parts, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth = max(depth - 1, 0)
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    out: list[str] = []
    for part in (p.strip() for p in parts):
        if out and part and "=" not in part:  # ``split=a,b``: a comma inside a plain value stays
            out[-1] += f",{part}"
        elif part:
            out.append(part)
    return out


def _override_key(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise _fail(item, "expected key=value (e.g. views=4 or cameras.fill=[0.5,0.7])")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p.strip() or p != p.strip() for p in key.split(".")):
        raise _fail(item, "the key before '=' must be a dotted name such as cameras.fill")
    return key, raw


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Return a copy of ``data`` with ``a.b.c=value`` overrides applied (values parsed as YAML).

    Errors name the key: ``views: '[1,' is not a YAML value (...)``.
    """
    out = _deepcopy(data)
    for item in overrides:
        key, raw = _override_key(item)
        node = out
        parts = key.split(".")
        for i, p in enumerate(parts[:-1]):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise _fail(".".join(parts[: i + 1]), f"is not a section, so {key} cannot be set")
        try:
            node[parts[-1]] = yaml.safe_load(raw) if raw.strip() else ""
        except (yaml.YAMLError, RecursionError) as err:
            problem = getattr(err, "problem", None) or type(err).__name__
            raise _fail(
                key, f"{raw!r} is not a YAML value ({problem}); quote it or fix the brackets"
            ) from None
    return out


def _deepcopy(d: Any) -> Any:
    return {k: _deepcopy(v) for k, v in d.items()} if isinstance(d, dict) else d


MAX_CONFIG_BYTES = 1 << 20
"""A config file is a page of settings; anything larger is refused before parsing."""


def read_yaml_file(path: str | Path) -> Any:
    """Parse a small YAML file; errors (missing, too large, not UTF-8, not YAML) name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file does not exist; check the path")
    if path.stat().st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: {path.stat().st_size} bytes is too large for a config file (max 1 MiB)")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {err.start}: {raw[err.start : err.start + 1]!r}); "
            "save the file as UTF-8"
        ) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"{path}: not valid YAML{at} ({problem}); fix the syntax") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to be a config file") from None


def load_config(cls: type[T], path: str | Path | None = None, overrides: Sequence[str] = ()) -> T:
    """Defaults of ``cls``, updated by a YAML file (if given), then by ``key=value`` overrides.

    An error names the file for a key the file set, the key alone for an override.
    """
    data: dict = {}
    source = "defaults"
    if path is not None:
        path = Path(path)
        data = read_yaml_file(path)
        data = {} if data is None else data
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping of settings")
        source = str(path)
    data = apply_overrides(data, overrides)
    set_keys = [_override_key(item)[0] for item in overrides]

    def source_of(key: str) -> str:
        # An override's own key, a key inside an overridden section, or a section holding one.
        for k in set_keys:
            if key == k or key.startswith((f"{k}.", f"{k}[")) or (key and k.startswith(f"{key}.")):
                return ""
        return source

    return config_from_dict(cls, data, source=source_of)


def check_config(cfg: T, *, source: str = "config") -> T:
    """Check a config built in code (``RenderConfig(views=0)``) as :func:`load_config` would; returns it."""
    return config_from_dict(type(cfg), _shallow_fields(cfg), source=source)


def _shallow_fields(cfg: Any) -> dict:
    return {
        f.name: _shallow_fields(v) if dataclasses.is_dataclass(v := getattr(cfg, f.name)) else v
        for f in dataclasses.fields(cfg)
        if f.init
    }


# --- config fields as command-line flags -------------------------------------------------------------


def _strip(tp: Any) -> tuple[Any, list]:
    """``Annotated[T | None, marks]`` → (T-or-union, marks)."""
    marks: list = []
    while get_origin(tp) is Annotated:
        tp, *more = get_args(tp)
        marks += more
    return tp, marks


def scalar_fields(cls: type) -> dict[str, Any]:
    """The top-level fields of ``cls`` that are not nested configs, with their (annotated) types."""
    hints = get_type_hints(cls, include_extras=True)
    return {
        f.name: hints[f.name]
        for f in dataclasses.fields(cls)
        if f.init and not dataclasses.is_dataclass(_strip(hints[f.name])[0])
    }


def describe_type(tp: Any) -> str:
    """A short human description of a field type, with its range (``int in [1, 100]``)."""
    tp, marks = _strip(tp)
    origin = get_origin(tp)
    ranges = [m.describe() for m in marks if isinstance(m, Range)]
    needs = [m.needs for m in marks if isinstance(m, Check)]
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        text = " | ".join(describe_type(a) for a in args) + (
            " | null" if len(args) < len(get_args(tp)) else ""
        )
    elif origin is Literal:
        text = "|".join(str(a) for a in get_args(tp))
    elif origin in (tuple, list):
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            items = [describe_type(a) for a in args]
            names = ",".join("abcdefgh"[i] for i in range(len(items)))
            text = f"{names} of {items[0]}" if len(set(items)) == 1 else f"{names}: {', '.join(items)}"
        else:
            text = f"list of {describe_type(args[0]) if args else 'values'}"
    else:
        text = {bool: "true|false", int: "int", float: "number", str: "text", Path: "path"}.get(tp, str(tp))
    for r in ranges:
        text += f" {r}" if r.startswith(("<", ">")) else f" in {r}"
    if needs:
        text += f" ({'; '.join(needs)})"
    return text


def field_comments(cls: type) -> dict[str, str]:
    """The ``# comment`` beside or just above each field line of a dataclass's source (empty if none)."""

    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, str] = {}
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.add(tok.start[0])
    out: dict[str, str] = {}
    for node in ast.parse(source).body[0].body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            above, line = [], node.lineno - 1
            while line in comments and line not in code_lines:
                above.insert(0, comments[line])
                line -= 1
            beside = comments.get(node.end_lineno, "") if node.end_lineno in code_lines else ""
            out[node.target.id] = "; ".join(c for c in [*above, beside] if c)
    return out


def field_help(cls: type) -> dict[str, str]:
    """``--flag`` help for each scalar field: type and range, default (or ``required``), and the field's
    comment."""
    comments = field_comments(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for name, tp in scalar_fields(cls).items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if default is dataclasses.MISSING:
            text = f"{describe_type(tp)}; required"
        else:
            default = config_to_dict(default)
            shown = (",".join(map(str, default)) or "[]") if isinstance(default, list) else default
            if isinstance(shown, bool) or shown is None:
                shown = {True: "true", False: "false", None: "null"}[shown]
            text = f"{describe_type(tp)}; default {shown}"
        out[name] = f"{text}. {comments[name]}" if comments.get(name) else text
    return out


def flag_overrides(cls: type, flags: dict[str, Any]) -> list[str]:
    """Given command-line flags (None: not given) → ``key=value`` overrides for :func:`load_config`.

    Text and path fields are passed verbatim (``--out 'a: b'`` is a folder name, not YAML); a pair field
    also takes ``512,384``, ``512x384`` or ``3/16`` without brackets.
    """
    fields = scalar_fields(cls)
    out = []
    for key, value in flags.items():
        if value is None:
            continue
        base, _ = _strip(fields[key])
        if get_origin(base) in (Union, types.UnionType):
            base = next((a for a in get_args(base) if a is not type(None)), base)
            base, _ = _strip(base)
        if base in (str, Path) and not (isinstance(value, str) and value.strip() in ("null", "~")):
            value = "'" + str(value).replace("'", "''") + "'"
        elif get_origin(base) is tuple and isinstance(value, str) and not value.strip().startswith("["):
            parts = [p.strip() for p in value.replace("x", ",").replace("/", ",").split(",")]
            value = "[" + ",".join(parts) + "]"
        out.append(f"{key}={value}")
    return out


def config_to_dict(cfg: Any) -> Any:
    """Dataclass → plain YAML/JSON-able nested dict (tuples become lists, paths strings)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [config_to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: config_to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def flat_dict(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested mapping (:func:`config_to_dict`'s) as ``{"dotted.key": value}``, leaves only."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flat_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the full config as YAML next to an output, atomically."""
    atomic_write_text(path, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
