"""The suite's command-line style, shared by the invoke tasks (``tasks.py``) and the module entry points
(``python -m train.cli``, ``python -m train.demo``).

**Flags come from a typed dataclass.** Every field of a command's frozen dataclass is one long flag
(``body_model_dir`` → ``--body-model-dir``, ``object_`` → ``--object``), and its help is derived from the
field by :func:`hoi.config.field_help`: type and range, default, and the ``# comment`` beside or above the
field. A new field is a new flag, and no help text is written twice. :class:`Flags` says how one command's
flags derive from its dataclass; :func:`config_task` turns it into an invoke task and :func:`add_flags`
into ``argparse`` arguments, so an invoke task and its module entry point cannot drift apart. Two kinds:

* a **config** (:func:`config_flags`; ``render``, ``latent``, ``pca``): the top-level fields of the config
  are flags, plus ``--config FILE`` (YAML) and ``--set key=value`` for any key, nested ones included.
  The file is read first, then ``--set``, then the flags given. Every flag takes a value
  (``--contact-sheet false``), so that a flag not given leaves the file's value alone.
* **options** (:func:`option_flags`; ``train``, ``evaluate``, ``demo``, …): the command's own settings,
  flags only. A ``bool`` field is a switch (``--resume``), a variable-length tuple a repeatable flag
  (``--data A --data B``), a field without a default a required flag (in invoke also a positional
  argument). ``set_target`` names a tuple field that ``--set key=value`` fills, for a config the command
  reads itself (the post-optimisation YAML of ``evaluate``, the run config of ``train``).

``--set`` is repeatable and also splits at commas outside brackets (``--set a=1,b=[2,3]``); the module
entry points also take bare ``key=value`` words as ``--set`` items.

**Errors are one line.** Any exception becomes ``error: <file, key or flag>: <what is wrong>; <what to do>``
on stderr (:func:`error_line`) and exit status 2 (130 when interrupted: the line names the command that
continues, the same one unless a task gives another as the ``KeyboardInterrupt``'s argument, as ``train``
does: ``--resume``). A bad option names its flag (``--limit: 0 is out of range; allowed >= 1``); a bad
config value names the file and the key, since it may come from the file, ``--set`` or a flag. ``--debug``
(or ``STACKFLOW_DEBUG=1``) lets the exception through with its traceback instead. A failed shell command of a task (``c.run``) keeps invoke's own report.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import os
import re
import sys
import types
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin, get_type_hints

import invoke
import yaml

from hoi.config import (
    ConfigError,
    describe_type,
    field_comments,
    field_help,
    flag_overrides,
    load_config,
    split_overrides,
)

__all__ = [
    "DEBUG_ENV",
    "DEBUG_HELP",
    "SET_HELP",
    "Flag",
    "Flags",
    "add_flags",
    "as_kwargs",
    "check_output_file",
    "config_flags",
    "config_task",
    "error_line",
    "exit_status",
    "option_flags",
    "parse_flags",
    "reports_errors",
    "task",
]

DEBUG_ENV = "STACKFLOW_DEBUG"
DEBUG_HELP = f"on an error, show the Python traceback (also: {DEBUG_ENV}=1)"
_SET_SPLIT = "repeatable, or comma-separated (commas inside [] stay)"
SET_HELP = f"key=value override of any config field, YAML value (e.g. cameras.fill=[0.5,0.7]); {_SET_SPLIT}"

# Errors a user can fix from the message alone; anything else is a bug and says so.
_USER_ERRORS = (ValueError, OSError, RuntimeError)

# What to run after Ctrl-C, for the tasks that continue by rerunning (render, evaluate) or start again.
_AFTER_INTERRUPT = "rerun the same command to continue where it stopped"

# Long flags only: invoke's automatic short flags gave `render` a `-h` (for --shard) that shadowed help.
_invoke_task = functools.partial(invoke.task, auto_shortflags=False)


# --- errors ------------------------------------------------------------------------------------------------


def error_line(err: BaseException) -> str:
    """``error: <file or key>: <what is wrong>; <what to do>`` on one line."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        text = f"{err.filename}: {err.strerror}"
    elif isinstance(err, SystemExit):
        text = str(err.code)
    elif isinstance(err, KeyboardInterrupt):
        # A task whose rerun is not the same command (train: --resume) says what to run as the argument.
        what = str(err.args[0]) if err.args and str(err.args[0]) else _AFTER_INTERRUPT
        text = f"interrupted; {what}"
    elif isinstance(err, MemoryError):
        text = "out of memory; use smaller sizes (resolution, instances, workers)"
    elif isinstance(err, KeyError) and err.args and isinstance(err.args[0], str) and " " in err.args[0]:
        text = err.args[0]  # a KeyError raised with a message (``KeyError("file: instance 'x' ...")``)
    elif isinstance(err, _USER_ERRORS) and str(err):
        text = str(err)
    else:
        text = f"internal error ({type(err).__name__}: {err}); rerun with --debug and report the traceback"
    return "error: " + " ".join(text.split())


def _debugging(flag: bool) -> bool:
    return bool(flag) or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0", "false", "no")


def _failure(err: BaseException, debug: bool) -> tuple[str, int] | None:
    """(error line, exit status) for an exception, or None where it must propagate as it is."""
    if _debugging(debug):
        return None
    if isinstance(err, SystemExit):  # an exit status, or sys.exit("message")
        return None if err.code in (None, 0) or isinstance(err.code, int) else (error_line(err), 2)
    return error_line(err), 130 if isinstance(err, KeyboardInterrupt) else 2


def reports_errors(body: Callable) -> Callable:
    """Give an invoke task body the suite's error style and a ``--debug`` flag (module docstring)."""
    sig = inspect.signature(body)

    @functools.wraps(body)
    def wrapper(c, *args, debug=False, **kwargs):
        try:
            return body(c, *args, **kwargs)
        except (invoke.Exit, invoke.UnexpectedExit):
            raise
        except BaseException as err:
            failed = _failure(err, debug)
            if failed is None:
                raise
            raise invoke.Exit(failed[0], code=failed[1]) from None

    debug_param = inspect.Parameter("debug", inspect.Parameter.KEYWORD_ONLY, default=False)
    wrapper.__signature__ = sig.replace(parameters=[*sig.parameters.values(), debug_param])
    return wrapper


def exit_status(call: Callable[[], object], *, debug: bool = False) -> int:
    """Run ``call`` in the suite's error style for a module entry point: 0, or the error line on stderr and
    its status (2; 130 when interrupted)."""
    try:
        call()
    except BaseException as err:
        failed = _failure(err, debug)
        if failed is None:
            raise
        print(failed[0], file=sys.stderr)
        return failed[1]
    return 0


def task(*args, help=None, **kwargs):
    """``invoke.task`` with long flags only, the suite's error style and ``--debug`` (:func:`reports_errors`)."""
    if len(args) == 1 and callable(args[0]) and not kwargs and help is None:
        return _invoke_task(reports_errors(args[0]), help={"debug": DEBUG_HELP})
    return lambda body: _invoke_task(
        reports_errors(body), *args, help={**(help or {}), "debug": DEBUG_HELP}, **kwargs
    )


def check_output_file(path: Path, *, key: str, suffix: str) -> Path:
    """Refuse an output file path that is a folder or has the wrong suffix (before any work is done)."""
    if path.is_dir():
        raise ValueError(f"{key}: {path} is a folder; give a file name such as {path / ('x' + suffix)}")
    if path.suffix != suffix:
        raise ValueError(f"{key}: {path} does not end in {suffix}; give a {suffix} file name")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{key}: {parent} is a file, so {path} cannot be written; choose another path")
    return path


# --- flags from a dataclass --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Flag:
    """One flag. ``name``: the Python name (``set_`` is ``--set``); ``kind``: ``value`` (takes a value),
    ``switch`` (a bool, no value) or ``list`` (takes a value, repeatable)."""

    name: str
    help: str
    kind: Literal["value", "switch", "list"] = "value"
    required: bool = False
    default: Any = None  # a switch's default; None for the others (not given)

    @property
    def option(self) -> str:
        """``--body-model-dir``; a one-letter name is a short flag (``-k``), as invoke makes it."""
        name = self.name.strip("_").replace("_", "-")
        return f"-{name}" if len(name) == 1 else f"--{name}"


def _strip_annotated(tp: Any) -> Any:
    while get_origin(tp) is Annotated:
        tp = get_args(tp)[0]
    return tp


def _without_none(tp: Any) -> Any:
    tp = _strip_annotated(tp)
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _strip_annotated(args[0]) if len(args) == 1 else tp
    return tp


def _is_list(tp: Any) -> bool:
    tp = _without_none(tp)
    args = get_args(tp)
    return get_origin(tp) is list or (get_origin(tp) is tuple and len(args) == 2 and args[1] is Ellipsis)


def _is_nested(tp: Any) -> bool:
    return dataclasses.is_dataclass(_strip_annotated(tp))


def _nested_help(cls: type, dotted: str) -> str:
    """The help of a nested field (``build.k``), as :func:`hoi.config.field_help` gives it."""
    *sections, last = dotted.split(".")
    for section in sections:
        cls = _strip_annotated(get_type_hints(cls, include_extras=True)[section])
    return field_help(cls)[last]


@dataclasses.dataclass(frozen=True)
class Flags:
    """The flags of one command, derived from the dataclass ``cls`` (module docstring).

    ``config_file``: ``cls`` is a config (``--config FILE`` and ``--set`` for any of its keys); else its
    fields are options, and ``set_target`` (a tuple field of ``cls``) is what ``--set`` fills, if any.
    ``extra``: more flags of a config, each setting a nested key (``{"k": "build.k"}``), with that field's help.
    """

    cls: type
    config_file: bool = True
    set_target: str | None = None
    extra: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        hints = get_type_hints(self.cls, include_extras=True)
        if self.config_file and self.set_target is not None:
            raise TypeError(f"{self.cls.__name__}: set_target is for options; a config's --set sets its keys")
        if self.set_target is not None and not _is_list(hints.get(self.set_target)):
            raise TypeError(f"{self.cls.__name__}: set_target {self.set_target!r} is not a tuple field")
        nested = [k for k, tp in hints.items() if _is_nested(tp)]
        if not self.config_file and (nested or self.extra):
            raise TypeError(
                f"{self.cls.__name__}: options are flat; {nested or list(self.extra)} need a config"
            )

    @functools.cached_property
    def flags(self) -> tuple[Flag, ...]:
        """Every flag but ``--debug`` (which :func:`task` and :func:`add_flags` add to each command)."""
        hints = get_type_hints(self.cls, include_extras=True)
        helps, comments = field_help(self.cls), field_comments(self.cls)
        out = []
        for f in dataclasses.fields(self.cls):
            if not f.init or _is_nested(hints[f.name]) or f.name == self.set_target:
                continue
            if self.config_file:  # a flag not given leaves the file's value: every flag takes a value
                out.append(Flag(f.name, helps[f.name]))
            elif _strip_annotated(hints[f.name]) is bool:  # no value; --no-X where the default is on
                out.append(Flag(f.name, comments.get(f.name) or f.name, "switch", default=f.default))
            elif _is_list(hints[f.name]):
                item = describe_type(get_args(_without_none(hints[f.name]))[0])
                text = ". ".join(t for t in [f"{item}; repeatable", comments.get(f.name)] if t)
                out.append(Flag(f.name, text, "list"))
            else:
                required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                out.append(Flag(f.name, helps[f.name], required=required))
        out += [Flag(name, _nested_help(self.cls, dotted)) for name, dotted in self.extra.items()]
        if self.config_file:
            out.append(Flag("config", f"YAML config file ({self.cls.__name__}); flags override it"))
            out.append(Flag("set_", SET_HELP, "list"))
        elif self.set_target is not None:
            comment = comments.get(self.set_target) or "key=value override"
            out.append(Flag("set_", f"{comment}; {_SET_SPLIT}", "list"))
        return tuple(out)

    def build(self, values: Mapping[str, Any]) -> Any:
        """``cls`` from flag values by Python name (None, or [] for a list flag: not given)."""
        names = {f.name for f in self.flags}
        unknown = sorted(set(values) - names)
        if unknown:
            raise TypeError(f"{self.cls.__name__}: unknown flag(s) {unknown}")
        values = {k: v for k, v in values.items() if v is not None and not (isinstance(v, list) and not v)}
        sets = split_overrides(_as_list(values.pop("set_", [])))
        if self.config_file:
            config = values.pop("config", None)
            given = {k: v for k, v in values.items() if k not in self.extra}
            dotted = [f"{self.extra[k]}={v}" for k, v in values.items() if k in self.extra]
            return load_config(self.cls, config, [*flag_overrides(self.cls, given), *dotted, *sets])
        missing = [f.option for f in self.flags if f.required and f.name not in values]
        if missing:
            raise ConfigError(f"{missing[0]}: required; give it (see --help)")
        if sets:
            values[self.set_target] = sets
        hints = get_type_hints(self.cls, include_extras=True)
        given = {k: _list_text(v, hints[k]) if _is_list(hints[k]) else v for k, v in values.items()}
        try:
            return load_config(self.cls, None, flag_overrides(self.cls, given))
        except ConfigError as err:
            raise self._naming_the_flag(err) from err

    def from_namespace(self, ns: argparse.Namespace) -> Any:
        """``cls`` from an ``argparse`` namespace of :func:`add_flags`' arguments."""
        return self.build({f.name: getattr(ns, f.name) for f in self.flags})

    def _naming_the_flag(self, err: ConfigError) -> ConfigError:
        """``limit: …`` → ``--limit: …`` (every key of options is a flag; ``--set`` fills ``set_target``)."""
        key, text = getattr(err, "key", ""), str(err)
        if not key or not text.startswith(f"{key}:"):
            return err
        top = re.match(r"[^.\[]*", key).group(0)
        option = "--set" if top == self.set_target else Flag(top, "").option
        out = ConfigError(option + key[len(top) :] + text[len(key) :])
        out.key = key
        return out


def config_flags(cls: type, *, extra: Mapping[str, str] | None = None) -> Flags:
    """The flags of a config dataclass: its top-level fields, ``extra``, ``--config`` and ``--set``."""
    return Flags(cls, config_file=True, extra=dict(extra or {}))


def option_flags(cls: type, *, set_target: str | None = None) -> Flags:
    """The flags of an options dataclass: its fields, and ``--set`` filling ``set_target`` if given."""
    return Flags(cls, config_file=False, set_target=set_target)


def _as_list(value: Any) -> list:
    if value is None:
        return []
    return [value] if isinstance(value, (str, Path)) else list(value)


def _list_text(items: Any, tp: Any) -> str:
    """A repeated flag's values as one YAML flow list; text items stay text (``--data 'a: b'``)."""
    item = _strip_annotated(get_args(_without_none(tp))[0])
    if item in (str, Path):
        values = [str(v) for v in _as_list(items)]
    else:
        values = [yaml.safe_load(v) if isinstance(v, str) else v for v in _as_list(items)]
    return yaml.safe_dump(values, default_flow_style=True, width=1 << 30).strip()


def as_kwargs(options: Any) -> dict[str, Any]:
    """An options dataclass's fields as keyword arguments (the function it runs takes the same names)."""
    return {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}


# --- invoke tasks ------------------------------------------------------------------------------------------


def config_task(spec: type | Flags, *, extra: Mapping[str, str] | None = None, name: str | None = None):
    """An invoke task whose flags are ``spec``'s (a :class:`Flags`, or a config dataclass with ``extra``
    flags: :func:`config_flags`), plus ``--debug``. The body is called as ``body(c, cfg)`` with the
    dataclass built from the flags; the task's ``flags`` attribute is the :class:`Flags`."""
    flags = spec if isinstance(spec, Flags) else config_flags(spec, extra=extra)
    required = [f.name for f in flags.flags if f.required]
    P = inspect.Parameter
    params = [P("c", P.POSITIONAL_OR_KEYWORD)]
    params += [P(name, P.POSITIONAL_OR_KEYWORD) for name in required]  # invoke: positional, or flags
    params += [P(f.name, P.KEYWORD_ONLY, default=f.default) for f in flags.flags if not f.required]

    def decorate(body: Callable) -> invoke.Task:
        def run(c, *args, **values):
            if len(args) > len(required):
                raise TypeError(f"{body.__name__}() takes {len(required)} positional flag(s): {required}")
            return body(c, flags.build({**dict(zip(required, args)), **values}))

        run.__signature__ = inspect.Signature(params)
        functools.update_wrapper(run, body, assigned=("__module__", "__name__", "__qualname__", "__doc__"))
        helps = {f.name: f.help for f in flags.flags}
        iterable = [f.name for f in flags.flags if f.kind == "list"]
        made = task(help=helps, iterable=iterable, name=name)(run)
        made.flags = flags
        return made

    return decorate


# --- argparse (module entry points) ------------------------------------------------------------------------


def add_flags(parser: argparse.ArgumentParser, flags: Flags) -> argparse.ArgumentParser:
    """Add ``flags`` (and ``--debug``) to an ``argparse`` parser, as :func:`config_task` gives them to invoke."""
    for f in flags.flags:
        kwargs: dict[str, Any] = {"dest": f.name, "help": f.help.replace("%", "%%")}
        if f.kind == "switch":
            kwargs["action"] = argparse.BooleanOptionalAction if f.default else "store_true"
        else:
            kwargs["metavar"] = f.name.strip("_").upper()
            kwargs["action"] = "append" if f.kind == "list" else "store"
            kwargs["required"] = f.required
        parser.add_argument(f.option, **kwargs)
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    return parser


def parse_flags(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse ``argv`` (default ``sys.argv[1:]``); bare ``key=value`` words anywhere are ``--set`` items."""
    args, rest = parser.parse_known_args(argv)
    stray = [r for r in rest if r.startswith("-") or "=" not in r]
    if stray or (rest and not hasattr(args, "set_")):
        parser.error(f"unrecognized arguments: {' '.join(stray or rest)}")
    if rest:
        args.set_ = [*(args.set_ or []), *rest]
    return args
