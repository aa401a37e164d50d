"""Node parameters: declaration with descriptors, startup checks, and the core configuration.

Shared by the tracker, mapper and slam nodes. A node lists its parameters as :class:`Spec`
rows; :class:`NodeParameters` declares them (type, description, range, read-only), checks
every value once at startup and raises :class:`ParameterError` naming the parameter (never a
traceback from deep inside the core), re-checks run-time changes of the writable ones, and
keeps the current values for the node to read. :func:`core_config` turns the engine's
parameters (``profile``, ``dataset_config``, ``config_files``, ``device``, ``losses``,
``full_budget``) into a :class:`~hero_slam_core.config.SlamConfig` with the same stack as the
``hero-slam`` command line.

Facts of rclpy (Jazzy, 7.1) this relies on, checked by the node tests:

- a parameter's type is fixed by its default: an integer in a params file for a double
  parameter is rejected (``slop: 1`` must be written ``slop: 1.0``), as in rclcpp;
- an empty list default would be typed BYTE_ARRAY, so string arrays are declared by type
  (``Parameter.Type.STRING_ARRAY``) and left unset; an empty YAML list (``losses: []``) is
  also "not set", so unset and empty mean the same here;
- descriptor ranges are enforced when declaring, so an out-of-range override fails at once;
- overrides for names a node never declares are silently ignored by rclpy, so a typo would
  fall back to the default: :meth:`NodeParameters.check_unknown` makes it an error.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
    qos_profile_system_default,
)

from hero_slam_core.config import (
    TRACKING_PROFILES,
    WARPING_LOSSES,
    SlamConfig,
    config_path,
    load_config,
)
from hero_slam_core.errors import ConfigError, UserError

QOS_CHOICES = ("sensor_data", "reliable", "system_default")
# Parameters every rclpy node has, or that rclpy declares itself.
_STANDARD = ("use_sim_time", "start_type_description_service")
_STANDARD_PREFIXES = ("qos_overrides.",)


class ParameterError(ParameterException):
    """A parameter value the node cannot start (or continue) with; the text names the parameter."""

    def __init__(self, name: str, message: str):
        Exception.__init__(self, f"parameter '{name}': {message}")
        self.parameter = name


@dataclass(frozen=True)
class Spec:
    """One node parameter: its default fixes its type (a list means a string array).

    ``choices`` restricts a string; ``minimum``/``maximum`` give the descriptor's range (numbers);
    ``check`` validates further and returns an error text or None; ``read_only`` parameters
    can only be set at startup (command line, params file, parameter_overrides).
    """

    name: str
    default: Any
    description: str
    read_only: bool = True
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    maximum: float | None = None
    check: Callable[[Any], str | None] | None = None

    @property
    def type_name(self) -> str:
        return _type_name(self.default)


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "double"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        return "string array"
    raise TypeError(f"unsupported parameter default {value!r}")


def _descriptor(spec: Spec) -> ParameterDescriptor:
    notes = []
    if spec.choices:
        notes.append(f"one of: {', '.join(spec.choices)}")
    descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.minimum is not None or spec.maximum is not None:
        low = -math.inf if spec.minimum is None else spec.minimum
        high = math.inf if spec.maximum is None else spec.maximum
        if isinstance(spec.default, bool) or not isinstance(spec.default, (int, float)):
            raise TypeError(f"{spec.name}: a range needs a numeric parameter")
        if isinstance(spec.default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(max(low, -2**63)), to_value=int(min(high, 2**63 - 1)), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
        notes.append(f"range [{low}, {high}]")
    descriptor.additional_constraints = "; ".join(notes)
    return descriptor


def _hint(spec: Spec, value: Any) -> str:
    if spec.type_name == "double" and isinstance(value, int) and not isinstance(value, bool):
        return f" (write {value}.0: a whole number is an integer to ROS)"
    if spec.type_name == "string array":
        return " (write a YAML list of strings, e.g. [a, b])"
    return ""


class NodeParameters:
    """Declares ``specs`` on ``node``, checks them, and keeps their current values.

    Read values with ``params["name"]`` (string arrays come back as lists, unset as []).
    Writable parameters may be changed at run time (``ros2 param set``); a change is checked
    like a startup value and, once accepted, is what ``params[name]`` returns.
    """

    def __init__(self, node: Node, specs: Iterable[Spec]):
        self.node = node
        self.specs: dict[str, Spec] = {}
        self._values: dict[str, Any] = {}
        for spec in specs:
            if spec.name in self.specs:
                raise ValueError(f"parameter '{spec.name}' listed twice")
            self.specs[spec.name] = spec
            self._values[spec.name] = self._declare(spec)
        node.add_on_set_parameters_callback(self._on_set)

    # ------------------------------------------------------------------ startup
    def _declare(self, spec: Spec) -> Any:
        descriptor = _descriptor(spec)
        default = Parameter.Type.STRING_ARRAY if spec.type_name == "string array" else spec.default
        try:
            declared = self.node.declare_parameter(spec.name, default, descriptor)
        except InvalidParameterTypeException:
            override = self._override(spec.name)
            raise ParameterError(
                spec.name, f"must be {'an' if spec.type_name == 'integer' else 'a'} {spec.type_name}, got {override!r}"
                f"{_hint(spec, override)}"
            ) from None
        except InvalidParameterValueException:
            raise ParameterError(spec.name, f"{self._override(spec.name)!r} {_range_text(spec)}") from None
        value = declared.value
        if spec.type_name == "string array":
            value = [] if value is None else list(value)
        problem = self._problem(spec, value)
        if problem:
            raise ParameterError(spec.name, problem)
        return value

    def _override(self, name: str) -> Any:
        # rclpy keeps a node's overrides (command line, params files, parameter_overrides) here;
        # only used to show the rejected value in an error message.
        overrides = getattr(self.node, "_parameter_overrides", {})
        parameter = overrides.get(name)
        return None if parameter is None else parameter.value

    def check_unknown(self, extra: Sequence[str] = ()) -> None:
        """Overrides for parameters this node never declared are errors (rclpy ignores them)."""
        overrides = getattr(self.node, "_parameter_overrides", {})
        known = set(self.specs) | set(_STANDARD) | set(extra)
        unknown = sorted(
            name for name in overrides
            if name not in known and not name.startswith(_STANDARD_PREFIXES) and not self.node.has_parameter(name)
        )
        if unknown:
            raise ParameterError(
                unknown[0], f"unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for node "
                f"'{self.node.get_name()}' (known: {', '.join(sorted(self.specs))})"
            )

    # ------------------------------------------------------------------ checks
    def _problem(self, spec: Spec, value: Any) -> str | None:
        if spec.choices and value not in spec.choices:
            return f"{value!r} is not one of {', '.join(spec.choices)}"
        if spec.check is not None:
            return spec.check(value)
        return None

    def _on_set(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            spec = self.specs.get(parameter.name)
            if spec is None:
                continue
            value = parameter.value
            if spec.type_name == "string array":
                value = [] if value is None else list(value)
            problem = self._problem(spec, value)
            if problem:
                return SetParametersResult(successful=False, reason=f"parameter '{spec.name}': {problem}")
        for parameter in parameters:  # all accepted: the descriptor checks ran before this callback
            if parameter.name in self.specs:
                value = parameter.value
                if self.specs[parameter.name].type_name == "string array":
                    value = [] if value is None else list(value)
                self._values[parameter.name] = value
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ values
    def __getitem__(self, name: str) -> Any:
        return self._values[name]

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)


def _range_text(spec: Spec) -> str:
    if spec.minimum is None and spec.maximum is None:
        return "is invalid"
    low = "-inf" if spec.minimum is None else spec.minimum
    high = "inf" if spec.maximum is None else spec.maximum
    return f"is out of range: must lie in [{low}, {high}]"


# ----------------------------------------------------------------------------- QoS


def qos_profile(name: str, depth: int) -> QoSProfile:
    """Input QoS by name: ``sensor_data`` (best effort: matches every camera driver),
    ``reliable`` (only reliable publishers), ``system_default`` (the RMW's defaults as they are).

    ``depth`` is the history depth of the first two.
    """
    if name == "sensor_data":
        base = qos_profile_sensor_data
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=base.reliability,
                          durability=base.durability)
    if name == "reliable":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    if name == "system_default":
        return qos_profile_system_default
    raise ParameterError("qos", f"{name!r} is not one of {', '.join(QOS_CHOICES)}")


# ----------------------------------------------------------------------------- the core


def _is_path(text: str) -> bool:
    return "/" in text or text.endswith((".yaml", ".yml"))


def _check_dataset_config(value: str) -> str | None:
    if not value:
        return "must name a shipped configuration (tum, replica, scannet, synthetic) or a YAML file"
    if _is_path(value):
        return None if Path(value).expanduser().is_file() else f"configuration file not found: {value}"
    try:
        config_path(value)
    except ConfigError as exc:
        return str(exc)
    return None


def _check_config_files(value: list[str]) -> str | None:
    missing = [f for f in value if not Path(f).expanduser().is_file()]
    return f"configuration file(s) not found: {', '.join(missing)}" if missing else None


def _unwritable(folder: Path) -> str | None:
    """Why outputs cannot go into ``folder`` (the writers create missing folders), or None."""
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def check_output_file(value: str) -> str | None:
    """A file the node writes at shutdown: refused at startup, not when the user's data is lost."""
    if not value:
        return None
    path = Path(value).expanduser()
    if path.is_dir():
        return f"{value} is a folder; name a file"
    problem = _unwritable(path.parent)
    return f"cannot write {value}: {problem}" if problem else None


def check_output_folder(value: str) -> str | None:
    """A folder the node saves into, on request and at shutdown (see :func:`check_output_file`)."""
    problem = _unwritable(Path(value).expanduser()) if value else None
    return f"cannot save into {value}: {problem}" if problem else None


def _check_losses(value: list[str]) -> str | None:
    if value == ["none"]:
        return None
    unknown = [name for name in value if name not in WARPING_LOSSES]
    if unknown:
        return f"unknown warping losses {unknown} (choose from {', '.join(WARPING_LOSSES)}, or [none])"
    return None


def _check_device(value: str) -> str | None:
    from hero_slam_core.slam import resolve_device

    try:
        resolve_device(value)
    except ConfigError as exc:
        return str(exc)
    return None


def core_specs(profile: str) -> list[Spec]:
    """The engine's parameters; ``profile`` is the node's default tracking profile."""
    return [
        Spec("profile", profile, "tracking profile (config/profiles/): hybrid = rendering + warping losses "
             "(needs the field, i.e. the slam node), feature_metric = warping losses only (live CPU tracking), "
             "rendering = Co-SLAM baseline", choices=TRACKING_PROFILES),
        Spec("dataset_config", "tum", "base core configuration: a shipped name (tum, replica, scannet, synthetic) "
             "or the path of a YAML file used in its place", check=_check_dataset_config),
        Spec("config_files", [], "extra core YAML files merged on top, in order (as hero-slam --config)",
             check=_check_config_files),
        Spec("device", "auto", "torch device: auto (CUDA when present), cpu, cuda or cuda:N", check=_check_device),
        Spec("full_budget", False, "on a CPU, keep the configuration's full ray/iteration budget instead of "
             "config/cpu.yaml (as hero-slam --full-budget)"),
        Spec("losses", [], "warping losses switched on (any of rgb, depth, kp, feat); empty = the "
             "configuration's; [none] = none", check=_check_losses),
    ]


def _stack(base: Path, files: list[Path], device: str | None, full_budget: bool, profile: str | None,
           losses: list[str] | None) -> SlamConfig:
    """hero_slam_core.cli.build_config's stack with a YAML file in place of the shipped dataset file."""
    from hero_slam_core.slam import resolve_device

    overrides: dict = {"device": device} if device else {}
    if losses is not None:
        overrides["warping"] = {"losses": losses}
    stack = [base]
    first = load_config(stack + files, overrides)
    if resolve_device(first.device).type == "cpu" and not full_budget:
        stack.append(config_path("cpu"))
    if profile is not None:
        stack.append(config_path(f"profiles/{profile}"))
    return load_config(stack + files, overrides)


def core_config(values: Mapping[str, Any]) -> SlamConfig:
    """SlamConfig of the core parameters: dataset file, cpu budget, profile, extra files, overrides."""
    from hero_slam_core.cli import build_config

    losses = list(values["losses"])
    losses_arg = None if not losses else ([] if losses == ["none"] else losses)
    files = [Path(f).expanduser() for f in values["config_files"]]
    dataset = values["dataset_config"]
    try:
        if _is_path(dataset):
            cfg = _stack(Path(dataset).expanduser(), files, values["device"], values["full_budget"],
                         values["profile"], losses_arg)
        else:
            cfg = build_config(dataset, files, values["device"], values["full_budget"], values["profile"], losses_arg)
    except UserError as exc:
        names = "dataset_config/config_files" if files else "dataset_config"
        raise ParameterError(names, f"invalid core configuration: {exc}") from None
    return cfg
