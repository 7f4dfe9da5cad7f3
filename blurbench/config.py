"""Typed configuration: dataclasses loadable from YAML/TOML, overridable from the command line.

Precedence (low to high): dataclass defaults < ``--config FILE`` (YAML or TOML) < explicit CLI options
< ``--set key=value`` pairs. The effective configuration is written beside every output
(``config.yaml``) by the command that produced it.
"""

from __future__ import annotations

import dataclasses
import enum
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import ConfigError

C = TypeVar("C")


def load_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file into a dict."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    text = path.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: cannot parse: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of option names to values")
    return data


def _coerce(value: Any, tp: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "")):
            if type(None) in args:
                return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, name)
            except (ConfigError, ValueError, TypeError) as e:
                errors.append(str(e))
        raise ConfigError(f"{name}: cannot interpret {value!r} as {tp}")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        elif not isinstance(value, (list, tuple)):  # one value (``--set KEY=10`` reads as a number): one element
            value = [value]
        inner = args[0] if args else str
        out = [_coerce(v, inner, name) for v in value]
        return tuple(out) if origin is tuple else out
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{name}: expected true/false, got {value!r}")
    if tp in (int, float) and isinstance(value, bool):
        raise ConfigError(f"{name}: expected {tp.__name__}, got {value!r}")
    if tp in (int, float, str):
        try:
            if tp is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            return tp(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected {tp.__name__}, got {value!r}") from None
    if isinstance(tp, type) and issubclass(tp, (str,)):
        return tp(value)
    return value


def build_config(cls: type[C], *layers: dict[str, Any] | None) -> C:
    """Instantiate dataclass ``cls`` from mappings applied in order; unknown keys are an error
    ("did you mean" included); values are coerced to the field types. Nested sections take ``section: {...}`` or
    ``section.option: value``. ``cls.CONFIG_ALIASES`` (a class variable, ``{shortcut: "section.option"}``, e.g.
    :data:`blurbench.slam.config.SLAM_ALIASES`) names keys that stand for a nested option."""
    import difflib

    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    nested = {n for n in names if dataclasses.is_dataclass(hints[n])}
    aliases: dict[str, str] = getattr(cls, "CONFIG_ALIASES", None) or {}
    values: dict[str, Any] = {}
    sub_layers: dict[str, list[dict[str, Any]]] = {n: [] for n in nested}
    for layer in layers:
        for k, v in (layer or {}).items():
            key = k.replace("-", "_")
            key = aliases.get(key, key)  # a shortcut (``blur_handling``) for a nested option
            head, _, rest = key.partition(".")
            if head in nested:  # a nested section: ``section: {...}`` or ``section.option: value``
                if rest:
                    sub_layers[head].append({rest: v})
                elif isinstance(v, dict):
                    sub_layers[head].append(v)
                elif dataclasses.is_dataclass(v):
                    sub_layers[head].append(dataclasses.asdict(v))
                else:
                    raise ConfigError(f"{head}: expected a mapping of {hints[head].__name__} options, got {v!r}")
                continue
            if key not in names:
                close = difflib.get_close_matches(key, names | set(aliases) | {f"{n}.*" for n in nested}, n=1)
                raise ConfigError(f"unknown option {k!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
            if isinstance(v, bool) and hints[key] is not bool:  # YAML 1.1 reads ``off``/``on`` as booleans
                spelt = [c for c in field_choices(cls, key) or () if isinstance(c, str) and c.lower() in (
                    ("on", "yes", "true") if v else ("off", "no", "false"))]
                v = spelt[0] if spelt else v
            values[key] = _coerce(v, hints[key], key)
    for n in nested:
        if sub_layers[n]:
            try:
                values[n] = build_config(hints[n], *sub_layers[n])
            except ConfigError as e:
                raise ConfigError(f"{n}.{e}") from None
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None


def parse_set_pairs(pairs: list[str] | None) -> dict[str, Any]:
    """``["a=1", "b.c=x"]`` -> ``{"a": "1", "b.c": "x"}`` (values are coerced later, by field type)."""
    out: dict[str, Any] = {}
    for p in pairs or []:
        if "=" not in p:
            raise ConfigError(f"--set expects KEY=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        out[k.strip()] = yaml.safe_load(v) if v.strip() else ""
    return out


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a (possibly nested) config dataclass; tuples become lists (YAML-friendly). A field with
    ``when=(other_field, value)`` metadata (e.g. the options of one deblurrer) is left out unless ``other_field``
    has that value."""
    import copy

    def plain(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out = {}
            for f in dataclasses.fields(v):
                when = f.metadata.get("when")
                if when is not None and getattr(v, when[0]) != when[1]:
                    continue
                out[f.name] = plain(getattr(v, f.name))
            return out
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return list(v) if isinstance(v, tuple) else copy.deepcopy(v)

    return plain(cfg)


def write_config(path: str | Path, cfg: Any, extra: dict[str, Any] | None = None) -> None:
    """Write the effective configuration as YAML (atomically)."""
    from .io import write_text_atomic  # not at the top: blurbench.io imports OpenCV, which `--help` does not need

    data = config_to_dict(cfg)
    if extra:
        data = {**extra, **data}
    write_text_atomic(path, yaml.safe_dump(data, sort_keys=False))


def field_help(cls: type, name: str) -> str:
    """The help text of option ``name`` of config dataclass ``cls``: its field's ``help`` metadata, the one place
    option help lives (``--help``, ``blurbench slam --list-options`` and the docs all read it from here)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get("help", "")
    raise KeyError(name)


def field_choices(cls: type, name: str) -> tuple[Any, ...] | None:
    """The allowed values of option ``name``: the arguments of a ``Literal`` type, the members of an ``Enum`` type,
    or the field's ``choices`` metadata; None when any value of its type is allowed."""
    tp = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(tp) if a is not type(None)] if typing.get_origin(tp) in (
        typing.Union, types.UnionType) else [tp]
    if len(args) == 1:
        tp = args[0]
    if typing.get_origin(tp) is typing.Literal:
        return typing.get_args(tp)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return tuple(m.value for m in tp)
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    choices = f.metadata.get("choices")
    return tuple(choices) if choices is not None else None


@dataclasses.dataclass(frozen=True)
class OptionInfo:
    """One leaf option of a (nested) config dataclass: ``key`` as ``--set`` takes it (``tracking.levels``)."""

    key: str
    type: Any
    default: Any
    help: str
    choices: tuple[Any, ...] | None


def type_name(tp: Any) -> str:
    """``int``, ``float | None``, ``tuple[int, ...]``: a field type as a user reads it."""
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def iter_options(cls: type, prefix: str = "", note: str = "") -> typing.Iterator[OptionInfo]:
    """Every leaf option of config dataclass ``cls``, nested sections recursively (``section.option``), in field
    order, with the default of ``cls()``. Options of a section with ``when=(field, value)`` metadata say so in their
    help (``[deblurrer=wiener only]``)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
        if dataclasses.is_dataclass(tp):
            when = f.metadata.get("when")
            sub_note = f" [{prefix}{when[0]}={when[1]} only]" if when else note
            yield from iter_options(tp, f"{prefix}{f.name}.", sub_note)
            continue
        yield OptionInfo(prefix + f.name, tp, default, field_help(cls, f.name) + note, field_choices(cls, f.name))


def format_value(v: Any) -> str:
    """A value written the way ``--set KEY=VALUE`` and the config files read it back (tuples comma-separated)."""
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, enum.Enum):
        return str(v.value)
    if isinstance(v, (tuple, list)):
        return ",".join(format_value(x) for x in v)
    return str(v)
