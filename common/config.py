"""Service configuration: one pydantic model per service, from TOML, environment and CLI flags.

Precedence (later wins): model defaults < TOML file < environment < CLI flags.
Environment variables: ``WEAKSIGHT_<SERVICE>__<FIELD>[__<SUBFIELD>]`` (e.g. ``WEAKSIGHT_SEGMENTER__BUS__MODE=client``);
values are parsed as JSON when they parse, else taken as strings.
CLI: ``--set field.sub=value`` (repeatable), plus the common bus flags every service has.
An invalid config fails at start with the field name and the bad value.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common.bus import BusConfig

C = TypeVar("C", bound="ServiceConfig")


class ConfigError(ValueError):
    pass


class ServiceConfig(BaseModel):
    """Fields every service has; each service subclasses this with its own."""

    model_config = ConfigDict(extra="forbid")
    instance: str = Field("", description="instance name (default: <host>-<pid>)")
    bus: BusConfig = Field(default_factory=BusConfig)
    log_level: str = "INFO"

    # nested settings tables whose fields an older (flat) config file, environment variable or ``--set`` may
    # still name at the top level: each source's flat names are moved into the table (`nest_flat`) before
    # the sources are merged, so precedence stays file < environment < flags whichever spelling each uses
    flat_compat: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def nest_flat(cls, data: dict) -> dict:
        """``{"tau": 0.6}`` -> ``{"settings": {"tau": 0.6}}`` for the tables in `flat_compat` (the nested
        spelling wins where one source gives both)."""
        if not cls.flat_compat or not isinstance(data, dict):
            return data
        out = dict(data)
        for name in cls.flat_compat:
            sub = cls.model_fields[name].annotation
            assert isinstance(sub, type) and issubclass(sub, BaseModel), f"{name}: not a nested model"
            flat = {k: out.pop(k) for k in list(out) if k in sub.model_fields and k not in cls.model_fields}
            if flat:
                nested = out.get(name, {})
                nested = nested.model_dump() if isinstance(nested, BaseModel) else nested
                out[name] = {**flat, **nested} if isinstance(nested, dict) else nested
        return out

    @model_validator(mode="before")
    @classmethod
    def _nest_flat(cls, data: Any) -> Any:
        return cls.nest_flat(data)  # a config made in code, e.g. LabelerConfig(tau=0.6)


def _set_path(d: dict, path: list[str], value: Any) -> None:
    for p in path[:-1]:
        nxt = d.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{'.'.join(path)}: {p} is not a table")
        d = nxt
    d[path[-1]] = value


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except (json.JSONDecodeError, ValueError):
        return text


def parse_overrides(items: list[str]) -> dict:
    """['a.b=1', 'c="x"'] -> {'a': {'b': 1}, 'c': 'x'}"""
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        _set_path(out, key.strip().split("."), _parse_value(value))
    return out


def env_overrides(service: str, environ: dict[str, str] | None = None) -> dict:
    environ = os.environ if environ is None else environ
    prefix = f"WEAKSIGHT_{service.upper()}__"
    out: dict = {}
    for k, v in environ.items():
        if k.startswith(prefix):
            _set_path(out, [p.lower() for p in k[len(prefix) :].split("__")], _parse_value(v))
    return out


def load_config(
    cls: type[C],
    service: str,
    path: str | Path | None = None,
    overrides: dict | None = None,
    environ: dict[str, str] | None = None,
) -> C:
    data: dict = {}
    # a ServiceConfig may take older flat names of its nested tables; other models (the demo's) take theirs
    nest = cls.nest_flat if issubclass(cls, ServiceConfig) else (lambda d: d)
    if path is not None:
        p = Path(path)
        try:
            toml = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {p}: invalid TOML ({e})") from None
        # a file may hold several services' tables: [segmenter], [bus]; or be flat for one service
        section = toml.get(service, toml)
        if "bus" in toml and service in toml:
            section = _merge({"bus": toml["bus"]}, section)
        data = _merge(data, nest(section))
    data = _merge(data, nest(env_overrides(service, environ)))
    data = _merge(data, nest(overrides or {}))
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            loc = ".".join(str(x) for x in err["loc"])
            val = err.get("input")
            lines.append(f"{service}.{loc}: {err['msg']} (got {val!r})")
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(lines)) from None


def effective_config_toml(cfg: BaseModel, service: str) -> str:
    """The effective config, as TOML a user can paste into a file."""
    data = json.loads(cfg.model_dump_json())

    def emit(table: dict, name: str) -> list[str]:
        scalars = [(k, v) for k, v in table.items() if not isinstance(v, dict) and v is not None]
        subs = [(k, v) for k, v in table.items() if isinstance(v, dict)]
        lines = [f"[{name}]"] + [f"{k} = {json.dumps(v)}" for k, v in scalars]
        for k, v in subs:
            lines += [""] + emit(v, f"{name}.{k}")
        return lines

    return "\n".join(emit(data, service)) + "\n"
