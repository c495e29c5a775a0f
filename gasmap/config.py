"""Typed, strict configuration.

Every stage has one frozen dataclass holding its defaults (``<Stage>Config``, defined next to the
stage in ``gasmap/<stage>/config.py`` so its owner edits one file).  This module assembles them into
the sections of ``config/config.yaml``, parses dictionaries strictly (unknown keys and wrong types are
a :class:`~gasmap.errors.ConfigError` naming the key), applies ``section.key=value`` overrides and
generates the JSON schema the workflow validates against (``workflow/schemas/config.schema.yaml``)
so the schema can never drift from the code.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

from gasmap.errors import ConfigError
from gasmap.floorplan.config import FloorplanConfig
from gasmap.geometry.config import GeometryConfig
from gasmap.report.config import BaselineConfig, ReportConfig
from gasmap.semantics.config import SemanticsConfig
from gasmap.subsample_config import SubsampleConfig
from gasmap.synth.config import SynthConfig

#: Config sections in pipeline order: section name -> dataclass.
SECTIONS: dict[str, type] = {
    "synth": SynthConfig,
    "subsample": SubsampleConfig,
    "geometry": GeometryConfig,
    "semantics": SemanticsConfig,
    "floorplan": FloorplanConfig,
    "baseline": BaselineConfig,
    "report": ReportConfig,
}

#: Top-level keys of config.yaml that are not stage sections.
WORKFLOW_KEYS = {"scenes": str, "results": str, "demo": bool}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert ``value`` to the annotated type ``tp``; raise ConfigError naming ``where``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {args}")
    if origin is Literal:
        if value not in get_args(tp):
            choices = ", ".join(repr(a) for a in get_args(tp))
            raise ConfigError(f"{where}: {value!r} is not one of {choices}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_coerce(k, kt, where): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    return value


def from_dict(cls: type, data: Any, where: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping; unknown keys and bad types raise ConfigError."""
    if data is None:
        data = {}
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]} (known keys of {where or cls.__name__}: "
            f"{', '.join(sorted(names))})")
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(value, hints[key], f"{where}.{key}" if where else key)
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None
    return obj


def to_dict(obj: Any) -> Any:
    """Dataclass (nested) -> plain dict/list structure suitable for YAML/JSON."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def parse_section(name: str, data: Any) -> Any:
    """Parse one section (e.g. the JSON a Snakemake rule passes to its stage)."""
    if name not in SECTIONS:
        raise ConfigError(f"unknown config section {name!r} (known: {', '.join(SECTIONS)})")
    if isinstance(data, str):
        try:
            data = json.loads(data) if data.strip() else {}
        except json.JSONDecodeError as exc:
            raise ConfigError(f"config section {name}: not valid JSON ({exc})") from None
    return from_dict(SECTIONS[name], data, name)


def parse_value(text: str) -> Any:
    """Parse the value part of ``section.key=value`` as YAML (so 3, 0.5, true, [1, 2] work)."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def set_dotted(raw: dict, assignment: str) -> None:
    """Apply one ``a.b.c=value`` override to the raw config mapping in place."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected section.key=value")
    key, text = assignment.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {assignment!r}: empty key")
    node = raw
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {assignment!r}: {part} is not a section")
        node = nxt
    node[parts[-1]] = parse_value(text)


def load_raw(path: str | Path | None) -> dict:
    """Read a YAML config file into a plain dict (missing file -> ConfigError)."""
    if path is None:
        return {}
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def validate(raw: dict) -> dict[str, Any]:
    """Validate a whole raw config; returns ``{section: ConfigObject}`` for every stage section."""
    unknown = sorted(set(raw) - set(SECTIONS) - set(WORKFLOW_KEYS))
    if unknown:
        raise ConfigError(f"unknown config key {unknown[0]} (sections: {', '.join(SECTIONS)}; "
                          f"workflow keys: {', '.join(WORKFLOW_KEYS)})")
    return {name: from_dict(cls, raw.get(name), name) for name, cls in SECTIONS.items()}


def defaults() -> dict[str, Any]:
    return {name: cls() for name, cls in SECTIONS.items()}


# ----------------------------------------------------------------------------------------------
# JSON schema generation (the workflow validates config.yaml against this before any job runs)

def _schema_for(tp: Any) -> dict:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp)]
        return {"anyOf": [_schema_for(a) for a in args]}
    if tp is type(None):
        return {"type": "null"}
    if origin is Literal:
        return {"enum": list(get_args(tp))}
    if origin in (list, tuple):
        args = [a for a in get_args(tp) if a is not Ellipsis]
        return {"type": "array", "items": _schema_for(args[0]) if args else {}}
    if origin is dict:
        args = get_args(tp)
        return {"type": "object", "additionalProperties": _schema_for(args[1]) if args else {}}
    if dataclasses.is_dataclass(tp):
        return _schema_for_dataclass(tp)
    return {bool: {"type": "boolean"}, int: {"type": "integer"}, float: {"type": "number"},
            str: {"type": "string"}}.get(tp, {})


def _schema_for_dataclass(cls: type) -> dict:
    hints = typing.get_type_hints(cls)
    props = {}
    for f in dataclasses.fields(cls):
        prop = _schema_for(hints[f.name])
        if f.metadata.get("help"):
            prop["description"] = f.metadata["help"]
        props[f.name] = prop
    out: dict = {"type": "object", "additionalProperties": False, "properties": props}
    if cls.__doc__:
        out["description"] = " ".join(cls.__doc__.split())
    return out


def json_schema() -> dict:
    props = {name: _schema_for_dataclass(cls) for name, cls in SECTIONS.items()}
    props.update({"scenes": {"type": "string", "description": "path of the scene sheet (TSV)"},
                  "results": {"type": "string", "description": "results folder"},
                  "demo": {"type": "boolean", "description": "add the synthetic demo scene"}})
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "description": "gasmap workflow configuration (generated by `python -m gasmap.config --schema`)",
            "type": "object", "additionalProperties": False, "properties": props}


def _yaml_scalar(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=1000).strip()
    return text[:-4].strip() if text.endswith("\n...") else text.removesuffix("...").strip()


def _render_dataclass(cls: type, obj: Any, indent: int) -> list[str]:
    lines = []
    pad = "  " * indent
    for f in dataclasses.fields(cls):
        value = getattr(obj, f.name)
        comment = f.metadata.get("help", "")
        if dataclasses.is_dataclass(value):
            if comment:
                lines.append(f"{pad}# {comment}")
            lines.append(f"{pad}{f.name}:")
            lines += _render_dataclass(type(value), value, indent + 1)
            continue
        line = f"{pad}{f.name}: {_yaml_scalar(to_dict(value))}"
        if comment:
            line += f"  # {comment}"
        lines.append(line)
    return lines


def render_yaml(workflow: dict | None = None) -> str:
    """The default config as commented YAML (one section per stage), as in config/config.yaml."""
    workflow = workflow or {"scenes": "config/scenes.tsv", "results": "results"}
    out = ["# gasmap workflow configuration.  Generated by `python -m gasmap.config --yaml`; every key is",
           "# optional (defaults shown) and unknown keys are an error.  Each stage sees only its own section.",
           ""]
    for key, value in workflow.items():
        out.append(f"{key}: {_yaml_scalar(value)}")
    for name, cls in SECTIONS.items():
        doc = " ".join((cls.__doc__ or name).split())
        out += ["", f"# --- {name}: {doc}", f"{name}:"]
        out += _render_dataclass(cls, cls(), 1)
    return "\n".join(out) + "\n"


if __name__ == "__main__":  # pragma: no cover - tiny tool
    import argparse
    import sys

    parser = argparse.ArgumentParser(description="Print the config JSON schema or the defaults.")
    parser.add_argument("--schema", action="store_true", help="print the JSON schema (YAML)")
    parser.add_argument("--yaml", action="store_true", help="print the commented default config.yaml")
    args = parser.parse_args()
    if args.schema:
        yaml.safe_dump(json_schema(), sys.stdout, sort_keys=False)
    elif args.yaml:
        sys.stdout.write(render_yaml())
    else:
        yaml.safe_dump({k: to_dict(v) for k, v in defaults().items()}, sys.stdout, sort_keys=False)
