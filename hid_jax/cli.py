"""A typed command line from a config dataclass, with named presets.

    config = parse_config(GridWorldExperiment, PRESETS, argv)

Every dataclass field becomes ``--field-name`` (``--help`` lists each with its
default); ``--preset NAME`` picks a set of defaults and explicit options override
it.  Bad values exit with code 2 and a message naming the option, before any
compilation.  A config with a ``resume`` field gets ``--resume RUN_DIR``: the options
saved in ``RUN_DIR/config.json`` become the defaults (explicit options still override;
the checkpoints refuse incompatible ones) and ``out`` is set to ``RUN_DIR``.
Hand-written over argparse rather than tyro: presets-with-overrides
and the exit-code contract are a few lines here, and it adds no dependency.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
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
    parser.add_argument("--preset", choices=list(presets), default=argparse.SUPPRESS,
                        help=f"named set of defaults; explicit options override it (default: {default_preset})")
    for field in dataclasses.fields(cls):
        if field.name == "preset":
            continue
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        by_preset = ", ".join(f"{p}={_show(v[field.name])}" for p, v in presets.items() if field.name in v)
        help_text = (field.metadata.get("help", "") + (f" [presets: {by_preset}]" if by_preset else "")).strip()
        # A bool option alone means true (``--overwrite``); it also takes a value (``--overwrite false``).
        flag = dict(nargs="?", const=True) if hints[field.name] is bool else {}
        parser.add_argument(
            "--" + field.name.replace("_", "-"), dest=field.name, type=_converter(hints[field.name]),
            default=argparse.SUPPRESS, help=f"{help_text} (default: {_show(default)})", **flag,
        )
    return parser


def parse_config(cls: Type[T], presets: Mapping[str, Mapping[str, Any]], argv: Optional[Sequence[str]] = None,
                 description: str = "", prog: Optional[str] = None) -> T:
    """Parse ``argv`` into ``cls``: preset defaults (or a resumed run's config), then explicit
    options, then ``validate()``; any bad value exits with code 2 naming the option."""
    parser = build_parser(cls, presets, description, prog)
    args = vars(parser.parse_args(argv))
    names = {f.name for f in dataclasses.fields(cls)}
    preset = args.pop("preset", None)
    resume = args.get("resume") if "resume" in names else None
    if resume:
        values = _resumed_values(parser, cls, resume)
        if preset is not None and preset != values.get("preset", preset):
            parser.error(f"--preset {preset}: the run in {resume} used --preset {values['preset']}; "
                         f"a resumed run keeps its preset")
        if args.get("overwrite"):
            parser.error("--overwrite and --resume exclude each other (overwrite starts afresh, resume continues)")
        if "out" in args and Path(args["out"]) != Path(resume):
            parser.error(f"--out {args['out']} and --resume {resume} name different run folders")
        values.update(args)
        values.update({k: v for k, v in (("out", resume), ("overwrite", False)) if k in names})
    else:
        preset = preset if preset is not None else next(iter(presets))
        values: Dict[str, Any] = dict(presets[preset])
        values.update(args)
        if "preset" in names:
            values["preset"] = preset
    try:
        config = cls(**values)
        if hasattr(config, "validate"):
            config.validate()
    except (ValueError, TypeError) as err:
        parser.error(str(err))  # exits with code 2
    return config


def _resumed_values(parser: argparse.ArgumentParser, cls: Type[T], run_dir: str) -> Dict[str, Any]:
    """The options saved in ``run_dir/config.json``, typed as ``cls``'s fields (exit 2 if unusable)."""
    path = Path(run_dir) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        parser.error(f"--resume {run_dir}: not a run folder (no config.json)")
    except (OSError, ValueError) as err:
        parser.error(f"--resume {run_dir}: cannot read {path} ({err})")
    if not isinstance(saved, dict):
        parser.error(f"--resume {run_dir}: {path} does not hold an options object")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(saved) - names)
    if unknown:
        parser.error(f"--resume {run_dir}: its config.json has options this experiment lacks ({', '.join(unknown)}); "
                     f"was it written by another experiment?")
    values = {}
    for name, value in saved.items():
        origin = typing.get_origin(hints[name])
        values[name] = tuple(value) if origin in (tuple, typing.Tuple) and isinstance(value, list) else value
    return values


def require(condition: bool, option: str, message: str) -> None:
    """For ``validate()``: raise ValueError("--option message") unless ``condition``."""
    if not condition:
        raise ValueError(f"--{option.replace('_', '-')} {message}")


def require_positive(config: Any, *names: str, minimum: int = 1) -> None:
    """Every named field is >= ``minimum`` (steps, envs, seeds ...)."""
    for name in names:
        value = getattr(config, name)
        require(value >= minimum, name, f"must be >= {minimum}, got {value}")


def require_choice(config: Any, name: str, choices: Sequence[Any]) -> None:
    value = getattr(config, name)
    require(value in choices, name, f"must be one of {list(choices)}, got {value!r}")


def require_exclusive(config: Any, a: str, b: str, why: str = "") -> None:
    """At most one of two options is set (truthy)."""
    if getattr(config, a) and getattr(config, b):
        raise ValueError(f"--{a.replace('_', '-')} and --{b.replace('_', '-')} exclude each other"
                         + (f" ({why})" if why else ""))


def field(default: Any, help: str) -> Any:
    """A dataclass field with a ``--help`` text."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple for sequence defaults")
    return dataclasses.field(default=default, metadata={"help": help})
