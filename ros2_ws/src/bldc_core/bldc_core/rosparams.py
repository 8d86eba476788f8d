"""ROS parameters from the dataclasses, so nodes never re-type a default (rclpy imported on first call).

`declare_fields(node, prefix, obj)` declares one read-only parameter per dataclass field, default =
the field's value, description = the comment beside the field in its source; `user_overrides(node)`
lists what was given on the command line / YAML, so a node can hand exactly those to
params_from_mapping / effects_from_mapping, whose errors name the bad field.
"""

from __future__ import annotations

import dataclasses
import inspect
import re

_FIELD = re.compile(r"^(\w+)\s*:\s*[^=]+=")


def field_docs(cls) -> dict[str, str]:
    """{field: comment} from the source of a dataclass: an inline `# ...` or the comment block above a
    group of fields, plus the class docstring's first line; {} when the source is unavailable."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    docs, block, after_field = {}, [], False
    for line in src.splitlines()[1:]:
        s = line.strip()
        if s.startswith("#"):
            block = [] if after_field else block
            block.append(s.lstrip("#").strip())
            after_field = False
        elif _FIELD.match(s):
            inline = s.split("#", 1)[1].strip() if "#" in s else ""
            docs[_FIELD.match(s).group(1)] = "; ".join(x for x in (" ".join(block), inline) if x)
            after_field = True
        elif not s or s.startswith(("def ", "@")):
            block, after_field = [], False
    return docs


#: Unit suffixes of the field names (longest match wins).
UNITS = {"_ohm": "ohm", "_h": "H", "_wb": "Wb", "_kgm2": "kg m^2", "_nms": "N m s", "_nm": "N m", "_a": "A",
         "_v": "V", "_s": "s", "_rad": "rad", "_rad_s": "rad/s", "_rpm": "rpm", "_a_per_rad_s": "A/(rad/s)",
         "_a_per_rad": "A/rad", "_hz": "Hz", "_scale": "factor", "_gain_alpha": "factor", "_gain_beta": "factor"}


def unit_of(name: str) -> str:
    hits = [s for s in UNITS if name.endswith(s) or ("_" + name).endswith(s)]
    return UNITS[max(hits, key=len)] if hits else ""


def describe(cls, name: str, default) -> str:
    doc = field_docs(cls).get(name, "")
    unit = unit_of(name)
    head = (inspect.getdoc(cls) or "").splitlines()[0] if inspect.getdoc(cls) else ""
    head = "" if head.startswith(cls.__name__ + "(") else head  # dataclass' generated signature
    where = f"[{unit}] " if unit else ""
    parts = [p for p in (doc, f"{where}default {default!r} ({cls.__name__}.{name})", head) if p]
    return ". ".join(parts)


def declare_fields(node, prefix: str, obj) -> list[str]:
    """Declare `prefix.field` for every field of dataclass `obj` (nested dataclasses recurse); returns
    the names. Numbers are dynamically typed so `-p load.jd_kgm2:=1` (an int) is accepted."""
    from rcl_interfaces.msg import ParameterDescriptor

    names = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}.{f.name}" if prefix else f.name
        if dataclasses.is_dataclass(value):
            names += declare_fields(node, name, value)
            continue
        desc = ParameterDescriptor(description=describe(type(obj), f.name, value), read_only=True,
                                   dynamic_typing=True)
        node.declare_parameter(name, value, desc)
        names.append(name)
    return names


def declare(node, name: str, default, description: str, read_only: bool = True):
    """One parameter with a description; numbers are dynamically typed (coerce them with to_number)."""
    from rcl_interfaces.msg import ParameterDescriptor

    numeric = isinstance(default, (int, float)) and not isinstance(default, bool)
    desc = ParameterDescriptor(description=description, read_only=read_only, dynamic_typing=numeric)
    return node.declare_parameter(name, default, desc)


def user_overrides(node) -> dict:
    """{name: value} of the parameters given at start-up (--ros-args -p / --params-file), declared or not."""
    over = getattr(node, "_parameter_overrides", {})  # rclpy keeps them here (Humble..Rolling)
    return {k: p.value for k, p in over.items() if k != "use_sim_time"}


def to_number(name: str, value, like):
    """Coerce a parameter value to the type of `like` (int fields must be whole numbers)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"parameter {name!r} must be a number, got {value!r}")
    if isinstance(like, int) and not isinstance(like, bool):
        if float(value) != int(value):
            raise ValueError(f"parameter {name!r} must be a whole number, got {value!r}")
        return int(value)
    return float(value)
