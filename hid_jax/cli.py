"""A typed command line from a config dataclass, with named presets.

    config = parse_config(GridWorldExperiment, PRESETS, argv)

Every dataclass field becomes ``--field-name`` (``--help`` lists each with its
default); ``--preset NAME`` picks a set of defaults and explicit options override
it.  Bad values exit with code 2 and a message naming the option, before any
compilation.  Hand-written over argparse rather than tyro: presets-with-overrides
and the exit-code contract are a few lines here, and it adds no dependency.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from typing import Any, Dict, Mapping, Optional, Sequence, Type, TypeVar

T = TypeVar("T")


def _parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _converter(annotation) -> Any:
    """argparse ``type=`` for a field annotation (int, float, str, bool, tuples of those)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Union:  # Optional[X]
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _converter(args[0])
    if origin in (tuple, typing.Tuple):
        inner = _converter(typing.get_args(annotation)[0])

        def parse_tuple(text: str):
            return tuple(inner(part) for part in text.split(",") if part.strip())

        return parse_tuple
    if annotation is bool:
        return _parse_bool
    if annotation in (int, float, str):
        return annotation
    raise TypeError(f"unsupported config field type {annotation!r}")


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def build_parser(cls: Type[T], presets: Mapping[str, Mapping[str, Any]], description: str = "",
                 prog: Optional[str] = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    hints = typing.get_type_hints(cls)
    default_preset = next(iter(presets))
    parser.add_argument("--preset", choices=list(presets), default=default_preset,
                        help="named set of defaults; explicit options override it")
    for field in dataclasses.fields(cls):
        if field.name == "preset":
            continue
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        by_preset = ", ".join(f"{p}={_show(v[field.name])}" for p, v in presets.items() if field.name in v)
        help_text = (field.metadata.get("help", "") + (f" [presets: {by_preset}]" if by_preset else "")).strip()
        parser.add_argument(
            "--" + field.name.replace("_", "-"), dest=field.name, type=_converter(hints[field.name]),
            default=argparse.SUPPRESS, help=f"{help_text} (default: {_show(default)})",
        )
    return parser


def parse_config(cls: Type[T], presets: Mapping[str, Mapping[str, Any]], argv: Optional[Sequence[str]] = None,
                 description: str = "", prog: Optional[str] = None) -> T:
    """Parse ``argv`` into ``cls``: preset defaults, then explicit options, then ``validate()``."""
    parser = build_parser(cls, presets, description, prog)
    args = vars(parser.parse_args(argv))
    preset = args.pop("preset")
    values: Dict[str, Any] = dict(presets[preset])
    values.update(args)
    if "preset" in {f.name for f in dataclasses.fields(cls)}:
        values["preset"] = preset
    try:
        config = cls(**values)
        if hasattr(config, "validate"):
            config.validate()
    except ValueError as err:
        parser.error(str(err))  # exits with code 2
    return config


def field(default: Any, help: str) -> Any:
    """A dataclass field with a ``--help`` text."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple for sequence defaults")
    return dataclasses.field(default=default, metadata={"help": help})
