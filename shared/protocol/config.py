"""Process configuration: a pydantic model, loaded from TOML, then environment, then ``--set``.

Precedence, lowest first: the model's defaults, the TOML file, environment variables, ``--set`` pairs.

- ``--set key=value`` and ``--set section.key=value``: the value is read as a TOML value when it parses
  as one (``3``, ``0.5``, ``true``, ``"text"``, ``[1, 2]``) and as plain text otherwise.
- Environment: ``SETLOC_<KEY>`` and ``SETLOC_<SECTION>__<KEY>`` (upper case), read the same way, for
  the keys the process's model has. The same environment is shared by every process of a stack, so
  variables naming keys a process does not have are ignored there; a wrong key in a file or in
  ``--set`` is an error that names it.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

C = TypeVar("C", bound=BaseModel)

ENV_PREFIX = "SETLOC_"


class ConfigError(ValueError):
    """A configuration that cannot be read or does not validate; the message says where and why."""


def parse_value(text: str) -> Any:
    """Read ``text`` as a TOML value, falling back to the text itself."""
    try:
        return tomllib.loads(f"x = {text}")["x"]
    except tomllib.TOMLDecodeError:
        return text


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{dotted}: {part} is a value, not a section")
        node = child
    node[parts[-1]] = value


def _env_overrides(model: type[BaseModel], env: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, field in model.model_fields.items():
        sub = field.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            for subname in sub.model_fields:
                var = f"{ENV_PREFIX}{name}__{subname}".upper()
                if var in env:
                    _set_path(out, f"{name}.{subname}", parse_value(env[var]))
        else:
            var = f"{ENV_PREFIX}{name}".upper()
            if var in env:
                out[name] = parse_value(env[var])
    return out


def merge_tree(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, section by section (nested dicts are merged, values replaced)."""
    merged = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(merged.get(k), dict):
            merged[k] = merge_tree(merged[k], v)
        else:
            merged[k] = v
    return merged


def load_config(
    model: type[C],
    file: str | Path | None = None,
    sets: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
) -> C:
    """Load ``model`` from an optional TOML ``file``, the environment and ``key=value`` overrides."""
    tree: dict[str, Any] = {}
    if file is not None:
        path = Path(file)
        try:
            tree = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    tree = merge_tree(tree, _env_overrides(model, os.environ if env is None else env))
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected key=value")
        _set_path(tree, key.strip(), parse_value(value.strip()))
    try:
        return model.model_validate(tree)
    except ValidationError as err:
        source = f" (file {file})" if file else ""
        raise ConfigError(f"invalid {model.__name__} configuration{source}:\n{explain(err)}") from None


def explain(err: ValidationError) -> str:
    """One indented line per error, naming the key at fault (``section.key: what is wrong``)."""
    lines = []
    for e in err.errors(include_url=False):
        where = ".".join(str(p) for p in e["loc"])
        lines.append(f"  {where}: {'unknown key' if e['type'] == 'extra_forbidden' else e['msg']}")
    return "\n".join(lines)
