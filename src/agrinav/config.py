"""Typed configuration: nested dataclasses loaded from YAML with ``--set key=value`` overrides.

Every parameter lives in the ``*Params`` dataclass of the module that uses it, with its default
and its unit in the field's docstring comment (Nav2 style). A scenario composes them. Loading is
strict: an unknown key, a value of the wrong type or an out-of-range value raises
:class:`ConfigError` naming the dotted key, before anything runs.

A ``*Params`` dataclass checks its own ranges in ``validate()`` by calling :func:`check`; the
loader calls ``validate()`` on every nested dataclass and prefixes the key path.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A bad configuration value. ``key`` is the dotted path, e.g. ``field.row_spacing_m``."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


def check(condition: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` for ``key`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(key, message)


def int_at_least(lo: int, what: str = "", unit: str = "", hi: int | None = None):
    """An ``argparse`` type: an int >= ``lo`` (and <= ``hi`` when given), else ``ArgumentTypeError`` saying
    so (``what`` names the value inside the message, for positional arguments; ``unit`` follows the bound)."""
    import argparse

    def parse(v: str) -> int:
        try:
            n = int(v)
        except ValueError:
            if not what:
                raise  # argparse's own "invalid int value: 'x'"
            raise argparse.ArgumentTypeError(f"{what} must be a whole number, got {v!r}") from None
        if n < lo or (hi is not None and n > hi):
            bound = f"in {lo}..{hi}" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"{what + ' ' if what else ''}must be {bound}"
                                             f"{' ' + unit if unit else ''}, got {n}")
        return n

    parse.__name__ = "int"  # argparse's "invalid int value: 'x'" for a non-number
    return parse


def seconds_above_zero(allow_inf: bool = False):
    """An ``argparse`` type: a number of seconds > 0, finite unless ``allow_inf`` (``inf``: never)."""
    import argparse

    def parse(v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            x = math.nan
        if not (x > 0 and (allow_inf or math.isfinite(x))):
            raise argparse.ArgumentTypeError(f"{v!r} must be a {'' if allow_inf else 'finite '}number of seconds "
                                             f"> 0{' (inf: never)' if allow_inf else ''}")
        return x

    return parse


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert a YAML value to the annotated type ``tp`` or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(e.message)
        raise ConfigError(key, "; ".join(errors))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return from_dict(tp, value, key)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(key, f"expected a list of {len(args)} items, got {value!r}")
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(key, f"expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-5" as a string
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(key, f"expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        v = float(value)
        if v != v:
            raise ConfigError(key, "NaN is not allowed")
        if v in (float("inf"), float("-inf")):  # no parameter here means "off" by infinity; each has a finite range
            raise ConfigError(key, f"must be a finite number, got {value!r}")
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping; unknown keys and bad types raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        raise ConfigError(
            _join(prefix, str(unknown[0])),
            f"unknown key (known keys here: {', '.join(sorted(fields))})",
        )
    kwargs = {k: _coerce(v, hints[k], _join(prefix, k)) for k, v in data.items()}
    obj = cls(**kwargs)
    validate(obj, prefix)
    return obj


def validate(obj: Any, prefix: str = "") -> None:
    """Call ``validate()`` on ``obj`` and every nested dataclass, prefixing key paths."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            validate(v, _join(prefix, f.name))
    fn = getattr(obj, "validate", None)
    if fn is not None:
        try:
            fn()
        except ConfigError as e:
            if prefix and not e.key.startswith(prefix + "."):
                raise ConfigError(_join(prefix, e.key), e.message) from None
            raise


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain dict/list structure (tuples become lists) for YAML/JSON output."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` -> (["a", "b"], yaml-parsed value). Raises ConfigError if malformed."""
    if "=" not in item:
        raise ConfigError(item, "an override must look like key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(key or item, "empty key in override")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(key, f"cannot parse value {raw!r}: {e.problem}") from None
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``key=value`` overrides to a nested dict (creating mappings as needed)."""
    for item in overrides:
        path, value = parse_override(item)
        node = data
        for part in path[:-1]:
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(".".join(path), f"{part!r} is not a mapping")
            node = nxt
        node[path[-1]] = value
    return data


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (PyYAML keeps the last one silently)."""


def _unique_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *base`: its keys may be overridden here
            continue
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:  # construct_mapping names an unhashable key itself
            continue
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"key {key!r} is given twice",
                                                    key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def check_out_folder(path: str | Path, option: str = "--out", file: bool = False, what: str = "the file") -> Path:
    """``path`` as an output folder that exists or can be made (``file``: as an output file, ``what``, whose
    folders can, and which is no directory); ConfigError naming ``option`` when a file or a dangling link
    stands at it or above it, or a folder above it cannot be searched."""
    out = Path(path)
    if file and out.is_dir():
        raise ConfigError(option, f"{out}: is a directory; give {what} to write")
    try:
        blocker = next((a for a in (out.parents if file else (out, *out.parents)) if a.exists() or a.is_symlink()),
                       None)
    except OSError as e:
        raise ConfigError(option, f"{out}: cannot be checked ({e})") from None
    if blocker is not None and blocker.is_symlink() and not blocker.exists():
        raise ConfigError(option, f"{out}: {blocker} is a link to nothing")
    if blocker is not None and not blocker.is_dir():
        raise ConfigError(option, f"{out}: {blocker} exists and is not a directory")
    return out


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping; errors name the file."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError("", f"{p}: is a directory, not a YAML file")
    if not p.is_file():
        raise ConfigError("", f"{p}: no such file")
    try:
        data = yaml.load(p.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader) or {}
    except UnicodeDecodeError as e:
        raise ConfigError("", f"{p}: not a text (UTF-8) file ({e})") from None
    except yaml.YAMLError as e:
        raise ConfigError("", f"{p}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError("", f"{p}: expected a mapping at the top level")
    return data


def load(cls: type, path: str | Path | None = None, overrides: list[str] | None = None) -> Any:
    """Load dataclass ``cls`` from an optional YAML file plus overrides."""
    data = load_yaml(path) if path else {}
    apply_overrides(data, overrides or [])
    return from_dict(cls, data)
