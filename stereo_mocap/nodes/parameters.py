"""The nodes' one way to have parameters: declared, read and checked from config dataclasses.

Every node parameter is a field of a config dataclass with tunable metadata
(``core.tunables``): the core's configs (``TrackerConfig``, ``HintGateConfig``,
``SkeletonTrackerConfig``, ...) or a node's own settings dataclass for what only the node
has (topics, frame ids, ``log_throttle_s``). ``declare_config`` declares each one read-only
with its description, unit and range in the ROS descriptor (``ros2 param describe`` shows
them), reads the values given and builds the config; a value out of range, of the wrong type
or not among the choices raises ``InvalidParameterError`` with one line naming the parameter, the
value and what is allowed (``run_node`` logs it as FATAL and exits 1).
"""

from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
    ParameterUninitializedException,
)
from rclpy.parameter import Parameter

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tunables import Tunable, tunable, tunables, with_values

_ARRAY_TYPES = {str: Parameter.Type.STRING_ARRAY, float: Parameter.Type.DOUBLE_ARRAY,
                int: Parameter.Type.INTEGER_ARRAY, bool: Parameter.Type.BOOL_ARRAY}


@dataclass(frozen=True)
class LogSettings:
    """Every node's logging parameter."""

    log_throttle_s: float = tunable(
        2.0, 'at most one log line per condition per this many seconds (the first of each '
        'cause is always logged)', 's', 0.0, 3600.0)


class InvalidParameterError(ParameterException, StereoMocapError):
    """A parameter value the node cannot use: out of range, of the wrong type, not a choice.

    Both a ``ParameterException`` (what rclpy raises for a bad override) and a
    ``StereoMocapError`` (what the nodes raise for bad configuration).
    """

    def __init__(self, message: str):
        Exception.__init__(self, message)


def descriptor(item: Tunable) -> ParameterDescriptor:
    """The read-only ROS descriptor of a tunable: its meaning, unit, range or choices."""
    out = ParameterDescriptor(description=item.meaning(), read_only=True)
    if item.choices is not None:
        out.additional_constraints = f'one of: {", ".join(item.choices)}'
    elif item.low is not None:
        if isinstance(item.default, int) and not isinstance(item.default, bool):
            out.integer_range = [IntegerRange(from_value=int(item.low), to_value=int(item.high),
                                              step=int(item.step or 1))]
        else:
            out.floating_point_range = [FloatingPointRange(
                from_value=float(item.low), to_value=float(item.high), step=0.0)]
    return out


def declare_config(node, config: Any, prefix: str = '') -> Any:
    """Declare a config dataclass's tunables on ``node``, read them and build the config.

    Args:
        node: the rclpy node (before any other use of these names).
        config: the config dataclass, or an instance whose values are the defaults.
        prefix: put before every parameter name (``'skeleton.'``).

    Returns:
        The config with the values given (command line, params file) or the defaults.

    Raises:
        InvalidParameterError: a value out of range, of the wrong type or not one of the choices.
        StereoMocapError: the values do not make a valid config (its own checks).
    """
    values = {}
    for item in tunables(config, prefix):
        values[item.name] = declare(node, item)
    return with_values(config, values, prefix)


def declare(node, item: Tunable) -> Any:
    """Declare one tunable on ``node`` and return its checked value (tuples for arrays)."""
    default = list(item.default) if isinstance(item.default, tuple) else item.default
    if isinstance(default, list) and not default:
        # An empty array has no type of its own: declare the type; unset reads as empty.
        default = _ARRAY_TYPES[item.item_type or str]
    try:
        node.declare_parameter(item.name, default, descriptor(item))
        value = node.get_parameter(item.name).value
    except ParameterUninitializedException:
        return ()
    except InvalidParameterValueException:
        raise InvalidParameterError(f'{item.name}:={_given(node, item)} is out of range: '
                               f'{item.allowed} ({item.meaning()})') from None
    except InvalidParameterTypeException:
        raise InvalidParameterError(
            f'{item.name}:={_given(node, item)} has the wrong type: expected {_kind(item)} '
            f'({item.meaning()})') from None
    if item.choices is not None and value not in item.choices:
        raise InvalidParameterError(f'{item.name}:={value!r} is not one of {item.allowed} '
                               f'({item.meaning()})')
    if isinstance(item.default, tuple):
        return tuple(value)
    return value


def _given(node, item: Tunable) -> str:
    """The value the user gave for a parameter that was refused (as typed: 20, 'x')."""
    # rclpy's exceptions carry the value only inside their text; the override is what was
    # given (the defaults are always valid).
    override = node._parameter_overrides.get(item.name)
    return repr(override.value) if override is not None else '?'


def _kind(item: Tunable) -> str:
    default = item.default
    if isinstance(default, bool):
        return 'true or false'
    if isinstance(default, int):
        return 'an integer'
    if isinstance(default, float):
        return 'a number with a decimal point (e.g. 2.0, not 2)'
    if isinstance(default, str):
        return 'a string'
    return 'an array like its default [' + ', '.join(map(str, default)) + ']'
