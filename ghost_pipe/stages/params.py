"""Job-file parameters declared once: a section's dataclass field is its key, its annotation the type, its
default the default, and `param(default, help)` its one-line help.

    @dataclass(frozen=True)
    class MeshParams:
        method: Literal["tsdf", "poisson", "none"] = param("tsdf", "how the mesh is made ...")
        voxel_size: float = param(0.0, "TSDF voxel, model units; 0 = ...")

The job spec checks a section's values against the annotations (`check_section`: bool, int, float (an
integer is taken as a float; NaN and inf refused), str, dict (a table), list, Literal[...] for fixed choices, Any for a key its
parse checks itself); each class's validate() keeps its range checks and calls `check_choices` for the
Literal keys of an instance built in code. `ghost-pipe config` prints the same declarations (`describe`).
Here, under stages/, so the stages' classes and the jobs' ([limits], [slurm]) can both use it.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from functools import cache
from typing import Any, Literal, get_args, get_origin, get_type_hints

HELP = "help"
SHOWN = "shown"        # metadata: the type as `ghost-pipe config` shows it, for a key annotated Any
MAX_HELP = 200


def param(default: Any, help: str, *, shown: str = "") -> Any:
    """A job-file key: the dataclass field with `default` (a fresh copy per instance for a dict or list) and
    its one-line `help` (and, for an Any key, how `ghost-pipe config` shows its type)."""
    if not help or "\n" in help or len(help) >= MAX_HELP:
        raise ValueError(f"a parameter's help is one line under {MAX_HELP} characters, got {help!r}")
    metadata = {HELP: help, **({SHOWN: shown} if shown else {})}
    if isinstance(default, (dict, list)):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a section as declared: name, type (the resolved annotation), default and help."""

    name: str
    type: Any
    default: Any
    help: str
    shown: str = ""

    @property
    def type_name(self) -> str:
        return self.shown or type_name(self.type)


def type_name(tp: Any) -> str:
    """How `ghost-pipe config` shows a type: bool, int, float, str, table, list, a|b|c for choices, any."""
    if get_origin(tp) is Literal:
        return "|".join(str(choice) for choice in get_args(tp))
    return {bool: "bool", int: "int", float: "float", str: "str", dict: "table", list: "list"}.get(tp, "any")


@cache
def keys(cls: type) -> tuple[Key, ...]:
    """The keys of a section's dataclass, in declaration order."""
    hints = get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        out.append(Key(f.name, hints[f.name], default, f.metadata.get(HELP, ""), f.metadata.get(SHOWN, "")))
    return tuple(out)


def choices(tp: Any) -> tuple | None:
    """The choices of a Literal type, None for another type."""
    return get_args(tp) if get_origin(tp) is Literal else None


def _choice_list(options: tuple) -> str:
    quoted = [f'"{o}"' if isinstance(o, str) else str(o) for o in options]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


def check_value(section: str, key: str, tp: Any, value: Any) -> Any:
    """`value` of `[section] key` checked against its type, as the job file gives it (an int taken as a
    float where a float is wanted); ValueError with the one-line reason, without the file's name."""
    options = choices(tp)
    if options is not None:
        if isinstance(value, bool) or value not in options:
            raise ValueError(f"[{section}] {key} must be {_choice_list(options)}, got {value!r}")
    elif tp is dict:
        if not isinstance(value, dict):
            raise ValueError(f"[{section}] {key} must be a table")
    elif tp is list:
        if not isinstance(value, list):
            raise ValueError(f"[{section}] {key} must be a list, got {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"[{section}] {key} must be true or false, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"[{section}] {key} must be a number, got {value!r}")
        value = float(value)
        # TOML has nan and inf; no parameter means either (a NaN passes every range check: x < 0 is false).
        if not math.isfinite(value):
            raise ValueError(f"[{section}] {key} must be a finite number, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"[{section}] {key} must be an integer, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ValueError(f"[{section}] {key} must be a string, got {value!r}")
    elif tp is not Any:
        raise TypeError(f"[{section}] {key}: a parameter cannot be declared {tp!r}")
    return value


def check_section(cls: type, section: str, values: dict) -> dict:
    """The values a job file gives `[section]` (a table of some of its keys), checked against `cls`'s
    declarations and converted (int -> float); ValueError naming the key (unknown keys: the known ones)."""
    declared = {k.name: k for k in keys(cls)}
    out = {}
    for key, value in values.items():
        if key not in declared:
            raise ValueError(f"unknown key [{section}] {key} (known: {', '.join(declared)})")
        out[key] = check_value(section, key, declared[key].type, value)
    return out


def check_choices(params: Any, section: str) -> None:
    """An instance's Literal keys within their choices (validate()'s check of a class built in code)."""
    for k in keys(type(params)):
        if choices(k.type) is not None:
            check_value(section, k.name, k.type, getattr(params, k.name))

