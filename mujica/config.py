"""Validated dataclass configs.

Every config is a dataclass deriving from `Config`. Fields carry their bounds in metadata
(`param(default, ge=0, ...)`), checked on construction, so a bad value fails at once with the
field's name. `from_dict` refuses unknown fields; `override("a.b=1")` sets a nested field
from the command line.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import os
import re
import tempfile
import typing
from typing import Any


class ConfigError(ValueError):
    """A config field is unknown, of the wrong type or out of range; bad input of any command, found
    before its work starts. The command line prints it as one line, `label` first."""

    label = "config error: "


class JobError(RuntimeError):
    """A job that cannot go on for a reason found while it ran (no robot on the link, every simulation
    failed): the command line prints it as one line and exits 1."""


class Interrupted(KeyboardInterrupt):
    """A stop by a signal other than SIGINT (SIGTERM, SIGHUP, ...), raised where Ctrl-C would raise
    KeyboardInterrupt, so that outputs stay whole and the exit status says which (128 + signum)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def raise_interrupted(signum, frame) -> None:
    """A signal handler: stop as Ctrl-C does."""
    raise Interrupted(signum)


_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device_name(name: str, field: str) -> None:
    """Refuse what is not a device name. Whether this machine has it is checked when a run starts:
    a checkpoint trained on a GPU must still load here."""
    if not _DEVICE.match(name):
        raise ConfigError(f"config field '{field}' = {name!r}: not a device (auto, cpu, cuda or cuda:N)")


_UNSET = object()


def param(default: Any, *, ge=None, gt=None, le=None, lt=None, choices=None, nonempty: bool = False,
          doc: str = "", absent: Any = _UNSET) -> Any:
    """A config field with bounds (for a tuple: on each value; `nonempty`: at least one value),
    checked when the config is built. `absent`: the value a saved config without the field means
    (it was written before the field existed and trained that way), where that is not the default."""
    meta = {k: v for k, v in dict(ge=ge, gt=gt, le=le, lt=lt, choices=choices, doc=doc).items() if v is not None}
    if nonempty:
        meta["nonempty"] = True
    if absent is not _UNSET:
        meta["absent"] = absent
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple or a nested Config for container defaults")
    if isinstance(default, Config):
        return dataclasses.field(default_factory=lambda: dataclasses.replace(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def nested(cls: type) -> Any:
    """A nested config field, default-constructed."""
    return dataclasses.field(default_factory=cls)


def _check_value(name: str, value: Any, hint: Any, meta: dict) -> Any:
    origin = typing.get_origin(hint) or hint
    if origin is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if origin is tuple and isinstance(value, list):
        value = tuple(value)
    if origin in (int, float, str, bool, tuple) and not isinstance(value, origin) or (
        origin in (int, float) and isinstance(value, bool)
    ):
        raise ConfigError(f"config field '{name}' must be {origin.__name__}, got {value!r}")
    if origin is tuple:
        args = typing.get_args(hint)
        elem = args[0] if args else None
        if elem is float:
            value = tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value)
        if elem in (int, float, str) and not all(isinstance(v, elem) for v in value):
            raise ConfigError(f"config field '{name}' must hold {elem.__name__} values, got {value!r}")
        if args and args[-1] is not Ellipsis and len(args) != len(value):
            raise ConfigError(f"config field '{name}' must have {len(args)} values, got {len(value)}")
    items = value if isinstance(value, tuple) else (value,)
    if meta.get("nonempty") and not items:
        raise ConfigError(f"config field '{name}' must hold at least one value, got {value!r}")
    for v in items:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        if not math.isfinite(v):  # a NaN passes every comparison below: refuse it by name
            raise ConfigError(f"config field '{name}' = {value!r} must be finite")
        for key, ok, word in (
            ("ge", lambda v, b: v >= b, ">="),
            ("gt", lambda v, b: v > b, ">"),
            ("le", lambda v, b: v <= b, "<="),
            ("lt", lambda v, b: v < b, "<"),
        ):
            if key in meta and not ok(v, meta[key]):
                raise ConfigError(f"config field '{name}' = {value!r} out of range: must be {word} {meta[key]}")
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"config field '{name}' = {value!r} must be one of {meta['choices']}")
    return value


@dataclasses.dataclass
class Config:
    """Base of every mujica config: validated on construction."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Config):
                continue
            setattr(self, f.name, _check_value(f"{type(self).__name__}.{f.name}", value, hints[f.name], dict(f.metadata)))
        self.validate()

    def validate(self) -> None:
        """Cross-field checks; subclasses raise ConfigError naming the field."""

    @classmethod
    def from_dict(cls, data: dict, prefix: str = "") -> "Config":
        if not isinstance(data, dict):
            raise ConfigError(f"config section '{prefix or cls.__name__}' must be a mapping, got {data!r}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        data = {k: v for k, v in data.items() if k not in getattr(cls, "REMOVED", ())}  # fields a saved config outlived
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"unknown config field '{prefix}{unknown[0]}' (known in {cls.__name__}: {', '.join(sorted(names))})"
            )
        # fields a saved config predates: the value they had then, where the default has changed since
        kwargs = {f.name: f.metadata["absent"] for f in dataclasses.fields(cls)
                  if "absent" in f.metadata and f.name not in data}
        for key, value in data.items():
            hint = hints[key]
            if isinstance(hint, type) and issubclass(hint, Config):
                value = hint.from_dict(value, f"{prefix}{key}.")
            kwargs[key] = value
        return cls(**kwargs)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def override(self, assignment: str) -> "Config":
        """A copy with one nested field set from 'path.to.field=value' (value as a Python literal)."""
        if "=" not in assignment:
            raise ConfigError(f"override '{assignment}' must look like 'section.field=value'")
        path, text = assignment.split("=", 1)
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text  # a bare word is a string
        data = self.to_dict()
        node = data
        keys = path.strip().split(".")
        for key in keys[:-1]:
            if not isinstance(node.get(key), dict):
                raise ConfigError(f"unknown config section '{key}' in override '{assignment}'")
            node = node[key]
        if keys[-1] not in node:
            raise ConfigError(f"unknown config field '{path.strip()}' in override '{assignment}'")
        node[keys[-1]] = value
        return type(self).from_dict(data)


def check_output_dir(path: str, what: str) -> None:
    """Refuse a folder that cannot be made or written, before any work: `what` names the option."""
    if not path:
        raise ConfigError(f"{what}: no folder given")
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ConfigError(f"{what} '{path}': '{probe}' is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} '{path}': '{probe}' is not writable")
    try:  # the access bits do not tell root, nor a read-only file system: try a file that vanishes on close
        tempfile.TemporaryFile(dir=probe).close()
    except OSError as err:
        raise ConfigError(f"{what} '{path}': '{probe}' is not writable ({err.strerror})") from None


def check_output_file(path: str, what: str, suffixes: tuple[str, ...] = ()) -> None:
    """Refuse an output file that could not be written (its folder, a folder in its place, its type)."""
    if not path or path.endswith(os.sep):
        raise ConfigError(f"{what} '{path}': a file name is needed")
    if os.path.isdir(path):
        raise ConfigError(f"{what} '{path}' is a folder, not a file")
    if suffixes and not path.lower().endswith(suffixes):
        raise ConfigError(f"{what} '{path}': must end in {' or '.join(suffixes)}")
    check_output_dir(os.path.dirname(os.path.abspath(path)), what)
