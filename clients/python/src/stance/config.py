"""The configuration keywords of ``gymnasium.make``, ``make_vec`` and ``StanceVecEnv``,
derived from the proto's descriptors (``stance.v1.EnvConfig``): field names, enum choices
and value types come from there, so a field added to the proto is a keyword here without
a hand-kept table. What a keyword leaves unset takes the server's default (``ListRobots``'s
``default_config``: :func:`server_defaults`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, TypeGuard

import numpy as np
from google.protobuf import json_format
from google.protobuf.descriptor import EnumDescriptor, FieldDescriptor
from google.protobuf.message import Message

from stance.v1 import stance_pb2 as pb


def enum_choices(enum: EnumDescriptor) -> dict[str, int]:
    """An enum's values by keyword name: ``GROUND_PRESET_EXPERIMENT_1`` is
    ``"experiment-1"`` (the prefix is the enum's name; UNSPECIFIED is left out)."""
    prefix = "".join("_" + c if c.isupper() else c for c in enum.name).lstrip("_").upper() + "_"
    return {
        value.name.removeprefix(prefix).lower().replace("_", "-"): value.number
        for value in enum.values
        if not value.name.endswith("_UNSPECIFIED")
    }


ROBOTS = enum_choices(pb.Robot.DESCRIPTOR)
AUTORESET = enum_choices(pb.AutoresetMode.DESCRIPTOR)
GROUND_PRESETS = enum_choices(pb.GroundPreset.DESCRIPTOR)
ACTUATION = enum_choices(pb.ActuationMode.DESCRIPTOR)
LEG_CONFIGURATIONS = enum_choices(pb.LegConfiguration.DESCRIPTOR)

_TASK = pb.Task.DESCRIPTOR
#: The server's default ``task.episode_steps`` (``ListRobots``; a test holds them equal).
DEFAULT_EPISODE_STEPS = 1000
#: Scalar task fields, each a keyword of its own (``energy_weight=...``).
TASK_FIELDS = tuple(f.name for f in _TASK.fields if f.type != FieldDescriptor.TYPE_MESSAGE)
#: Range task fields by keyword: ``speed`` and ``height`` are the commands.
COMMAND_FIELDS = {"speed": "speed_command", "height": "height_command"}
#: Keywords that take a dict of a sub-message's fields.
SECTIONS = {"randomization": pb.Randomization, "timing": pb.Timing, "mechanics": pb.Mechanics}
KEYWORDS = (
    "ground",
    "leg_configuration",
    "actuation",
    *COMMAND_FIELDS,
    *TASK_FIELDS,
    *SECTIONS,
)

_INTEGRAL = {
    FieldDescriptor.CPPTYPE_UINT32,
    FieldDescriptor.CPPTYPE_UINT64,
    FieldDescriptor.CPPTYPE_INT32,
    FieldDescriptor.CPPTYPE_INT64,
}


_INTEGRAL_BOUNDS = {
    FieldDescriptor.CPPTYPE_UINT32: (0, 2**32 - 1),
    FieldDescriptor.CPPTYPE_UINT64: (0, 2**64 - 1),
    FieldDescriptor.CPPTYPE_INT32: (-(2**31), 2**31 - 1),
    FieldDescriptor.CPPTYPE_INT64: (-(2**63), 2**63 - 1),
}


def set_field(message: Message, name: str, value: Any, label: str) -> None:
    """Sets scalar field ``name`` (a number) or Range field (a value or ``(low, high)``),
    naming the field by ``label`` when the value does not fit."""
    descriptor = message.DESCRIPTOR.fields_by_name[name]
    if descriptor.message_type is pb.Range.DESCRIPTOR:
        getattr(message, name).CopyFrom(_range(label, value))
        return
    integral = descriptor.cpp_type in _INTEGRAL
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError("a string, not a number")
        if isinstance(value, (bool, np.bool_)):
            raise TypeError("a bool, not a number")
        if integral:
            if int(value) != value:
                raise TypeError("not an integer")
            setattr(message, name, int(value))
        else:
            setattr(message, name, float(value))
    except (TypeError, ValueError) as error:
        if integral:
            low, high = _INTEGRAL_BOUNDS[descriptor.cpp_type]
            raise ValueError(
                f"{label} must be an integer in [{low}, {high}], got {value!r}"
                " (the server then checks the field's published range)"
            ) from None
        raise ValueError(f"{label} must be a number, got {value!r} ({error})") from None


def is_number(value: Any) -> TypeGuard[float]:
    """A real number as a keyword takes one: Python or numpy ints and floats, not bools."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _range(label: str, value: float | Sequence[float]) -> pb.Range:
    if is_number(value):
        return pb.Range(low=float(value), high=float(value))
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError("a string")
        low, high = value  # type: ignore[misc]
        if any(isinstance(v, (str, bytes, bool)) for v in (low, high)):
            raise TypeError("not numbers")
        return pb.Range(low=float(low), high=float(high))
    except (TypeError, ValueError):
        raise ValueError(f"{label} must be a number or (low, high), got {value!r}") from None


def _choice(name: str, choices: Mapping[str, int], value: Any) -> int:
    if isinstance(value, str) and value in choices:
        return choices[value]
    if isinstance(value, int) and not isinstance(value, bool) and value in choices.values():
        return value
    spelled = ", ".join(
        f"{number} ({word!r})" for word, number in sorted(choices.items(), key=lambda c: c[1])
    )
    raise ValueError(f"{name} must be one of {spelled}, got {value!r}")


def _section(message: Message, name: str, values: Mapping[str, Any]) -> None:
    if not isinstance(values, Mapping):
        raise ValueError(f"{name} must be a dict of its fields, got {values!r}")
    known = [f.name for f in message.DESCRIPTOR.fields]
    for field, value in values.items():
        if field not in known:
            raise TypeError(f"unknown {name} field {field!r}; known: {known}")
        set_field(message, field, value, f"config.{name}.{field}")


def _json_numbers(value: Any) -> Any:
    """``value`` with its non-finite floats as proto JSON spells them (``"NaN"``,
    ``"Infinity"``), which ``ParseDict`` otherwise refuses with a message of its own: the
    server then refuses them as it refuses any other field's, naming the field."""
    if isinstance(value, Mapping):
        return {key: _json_numbers(item) for key, item in value.items()}
    if isinstance(value, float | np.floating) and not np.isfinite(value):
        return "NaN" if np.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return value


def _known_fields(descriptor: Any, values: Mapping[str, Any], name: str) -> None:
    """A ``ValueError`` naming the first key of ``values`` (and of the dicts in it) that
    is no field of ``descriptor``'s message, with the fields' names as the docs spell them
    (``ParseDict``'s own error gives their JSON names: ``huntCrossley``)."""
    fields = {f.name: f for f in descriptor.fields} | {f.json_name: f for f in descriptor.fields}
    for key, value in values.items():
        field = fields.get(key)
        if field is None:
            known = [f.name for f in descriptor.fields]
            raise ValueError(f"{name}: no field {key!r}; known: {known}")
        if field.message_type is not None and isinstance(value, Mapping):
            _known_fields(field.message_type, value, f"{name}.{field.name}")


def _ground(config: pb.EnvConfig, value: Any) -> None:
    """A preset name, or explicit models as a dict in the proto's JSON form, e.g.
    ``{"normal": {"hunt_crossley": {...}}, "friction": {"lugre": {...}}}``."""
    if isinstance(value, Mapping):
        _known_fields(pb.GroundModels.DESCRIPTOR, value, "ground")
        try:
            json_format.ParseDict(_json_numbers(value), config.ground.models)
        except json_format.ParseError as error:
            raise ValueError(f"ground: {error}") from None
        # Present even when empty: the server then names the missing model, rather than
        # an empty dict meaning the default preset.
        config.ground.models.SetInParent()
        return
    config.ground.preset = _choice("ground", GROUND_PRESETS, value)  # type: ignore[assignment]


def make_config(**keywords: Any) -> pb.EnvConfig:
    """The service configuration for keyword arguments (those of ``gymnasium.make``).

    ``ground``: a preset (``experiment-1``, ``experiment-2``) or explicit ground models (a
    dict as the proto's ``GroundModels``); ``leg_configuration``: 1, 2 or their names
    (``series``, ``series-parallel``); ``actuation``: ``dc-motor`` or ``ideal``;
    ``speed``/``height``: commanded forward speed (m/s) and apex height (m), a value or a
    ``(low, high)`` range sampled per episode; every scalar field of ``Task``
    (:data:`TASK_FIELDS`); ``randomization``, ``timing``, ``mechanics``: dicts of those
    messages' fields. Unknown names raise ``TypeError``, values that do not fit
    ``ValueError`` naming the field by its path as the server names it
    (``config.task.energy_weight``); unset fields take the server's defaults.
    """
    unknown = sorted(set(keywords) - set(KEYWORDS))
    if unknown:
        raise TypeError(f"unknown configuration keywords {unknown}; known: {sorted(KEYWORDS)}")
    config = pb.EnvConfig()
    for name, value in keywords.items():
        if value is None:
            continue  # unset: the server's default
        if name == "ground":
            _ground(config, value)
        elif name == "leg_configuration":
            config.leg_configuration = _choice(name, LEG_CONFIGURATIONS, value)  # type: ignore[assignment]
        elif name == "actuation":
            config.actuation = _choice(name, ACTUATION, value)  # type: ignore[assignment]
        elif name in COMMAND_FIELDS:
            field = COMMAND_FIELDS[name]
            set_field(config.task, field, value, f"{name} (config.task.{field})")
        elif name in TASK_FIELDS:
            set_field(config.task, name, value, f"config.task.{name}")
        else:
            _section(getattr(config, name), name, value)
    return config


def server_defaults(robot: str = "hopper", client: Any = None) -> dict[str, Any]:
    """The server's full default configuration of ``robot`` (``ListRobots``) as a dict in
    the proto's JSON form (field names as in the proto)."""
    from stance.client import shared_client

    info = (client or shared_client()).robots()[robot]
    return json_format.MessageToDict(info.default_config, preserving_proto_field_name=True)


def default_keywords(robot: str = "hopper", client: Any = None) -> dict[str, Any]:
    """The server's default configuration of ``robot`` (:func:`server_defaults`) as keywords
    of :func:`make_config` (and ``gymnasium.make``): enum values by name, ``ground`` as its
    preset name or explicit models, ``speed``/``height`` and every range as ``(low, high)``,
    the task's scalars flat. ``make_config(**default_keywords())`` is the default
    configuration, written out."""
    from stance.client import shared_client

    info = (client or shared_client()).robots()[robot]
    # Zero-valued fields printed too: a range of [0, 0] is ``{"low": 0, "high": 0}``.
    defaults = json_format.MessageToDict(
        info.default_config,
        preserving_proto_field_name=True,
        always_print_fields_with_no_presence=True,
    )

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            if set(value) == {"low", "high"}:
                return (value["low"], value["high"])
            return {k: plain(v) for k, v in value.items()}
        return value

    def by_name(choices: Mapping[str, int], enum: Any, value: str) -> str:
        number = enum.Value(value)
        return next(name for name, n in choices.items() if n == number)

    keywords: dict[str, Any] = {}
    for name, value in defaults.items():
        if name == "actuation":
            keywords[name] = by_name(ACTUATION, pb.ActuationMode, value)
        elif name == "leg_configuration":
            keywords[name] = by_name(LEG_CONFIGURATIONS, pb.LegConfiguration, value)
        elif name == "ground":
            keywords[name] = (
                by_name(GROUND_PRESETS, pb.GroundPreset, value["preset"])
                if "preset" in value
                else value["models"]
            )
        elif name == "task":
            fields = {v: k for k, v in COMMAND_FIELDS.items()}
            keywords.update({fields.get(k, k): plain(v) for k, v in value.items()})
        else:
            keywords[name] = plain(value)
    return keywords
