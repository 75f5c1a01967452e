"""Config dataclass fields that describe themselves: meaning, unit, range, choices.

A tunable is a plain ``dataclasses.field`` whose ``metadata`` says what the field means, its
unit and the values a user may give it. The nodes declare their ROS parameters from these
(``nodes.parameters.declare_config``), and the README's parameter tables and the parameters
file are checked against them, so a new field is a documented, range-checked parameter at
once and the three cannot drift apart. Nothing here knows ROS.

A config's tunables are its fields with tunable metadata, and, one level down per nested
config dataclass, the nested config's tunables, named ``<field>.<name>`` (``detector.threshold``,
``fit.iterations``). Fields without it (internal limits such as ``HintGateConfig.max_pending``)
are not parameters.
"""

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

_KEY = 'tunable'


@dataclass(frozen=True)
class Tunable:
    """One parameter of a config dataclass, as its field metadata describes it.

    Attributes:
        name: the parameter name: ``prefix`` + the field path joined by dots, or the
            metadata's own ``name`` for a field whose parameter is named otherwise.
        path: the field names from the top config down to this field.
        default: the field's default (tuples as given; the node sends arrays as lists).
        description: what the value means (no unit: see ``unit``).
        unit: 'px', 's', 'm', 'Hz', ... or '' for a count, a ratio or a name.
        low, high: the accepted range, inclusive, or None for no range (both or neither).
        step: for an integer range, the accepted step from ``low`` (2 with an odd ``low``:
            odd values only), else None.
        choices: for a string, the accepted values, else None.
        item_type: for an array whose default is empty, the type of its items (``str``).
    """

    name: str
    path: tuple[str, ...]
    default: Any
    description: str
    unit: str = ''
    low: float | int | None = None
    high: float | int | None = None
    step: int | None = None
    choices: tuple[str, ...] | None = None
    item_type: type | None = None

    @property
    def allowed(self) -> str:
        """The accepted values in words: '1 to 8', 'odd integers 5 to 101', 'raw, compressed'."""
        if self.choices is not None:
            return ', '.join(self.choices)
        if self.low is None:
            return ''
        low, high = (str(v) if isinstance(v, int) else f'{v:g}' for v in (self.low, self.high))
        if self.step == 2:
            return f'{"odd" if self.low % 2 else "even"} integers {low} to {high}'
        return f'{low} to {high}'

    def meaning(self) -> str:
        """The description with the unit, e.g. 'LK window side at every pyramid level, px'."""
        return f'{self.description}, {self.unit}' if self.unit else self.description


def tunable(default: Any = dataclasses.MISSING, description: str = '', unit: str = '',
            low: float | int | None = None, high: float | int | None = None, *,
            step: int | None = None, choices: tuple[str, ...] | None = None,
            name: str | None = None, item_type: type | None = None,
            default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field that is a parameter.

    E.g. ``snap_radius_px: float = tunable(3.0, 'snap distance', 'px', 1e-6, 1000.0)``.

    Args:
        default: the default value (or ``default_factory``, as ``dataclasses.field``).
        description: what the value means, without the unit.
        unit: the unit ('px', 's', 'm', ...), '' for none.
        low: the smallest accepted value (with ``high``), or None for no range.
        high: the largest accepted value, inclusive.
        step: the accepted integer step from ``low`` (2: every other integer).
        choices: the accepted strings.
        name: the parameter's name when it is not the field's (a node's long-standing name).
        item_type: the item type of an array parameter whose default is empty.
        default_factory: as ``dataclasses.field``'s.

    Raises:
        ValueError: no description, or only one end of a range.
    """
    if not description:
        raise ValueError('a tunable needs a description')
    if (low is None) != (high is None):
        raise ValueError(f'{description!r}: give both ends of the range or neither')
    metadata = {_KEY: {'description': description, 'unit': unit, 'low': low, 'high': high,
                       'step': step, 'choices': None if choices is None else tuple(choices),
                       'name': name, 'item_type': item_type}}
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata=metadata)


def tunables(config: Any, prefix: str = '') -> list[Tunable]:
    """Every tunable of a config dataclass (a class or an instance), in field order.

    Args:
        config: the config dataclass, or an instance of it (its values are then the defaults).
        prefix: put before every name (``'skeleton.'``).

    Returns:
        One ``Tunable`` per parameter; a nested config's fields follow under ``<field>.``.
    """
    instance = config() if isinstance(config, type) else config
    return _walk(instance, prefix, ())


def _walk(instance: Any, prefix: str, path: tuple[str, ...]) -> list[Tunable]:
    out = []
    for field in dataclasses.fields(instance):
        value = getattr(instance, field.name)
        if dataclasses.is_dataclass(value):
            out += _walk(value, f'{prefix}{field.name}.', path + (field.name,))
            continue
        meta = field.metadata.get(_KEY)
        if meta is None:
            continue
        out.append(Tunable(
            name=meta['name'] or prefix + field.name, path=path + (field.name,), default=value,
            description=meta['description'], unit=meta['unit'], low=meta['low'],
            high=meta['high'], step=meta['step'], choices=meta['choices'],
            item_type=meta['item_type']))
    return out


def with_values(config: Any, values: Mapping[str, Any], prefix: str = '') -> Any:
    """A config built from parameter values, named as ``tunables(config, prefix)`` names them.

    Args:
        config: the config dataclass, or an instance (the values not given are its own).
        values: parameter name -> value; arrays may be lists (tuple fields get tuples).
        prefix: as for ``tunables``.

    Returns:
        A new instance (its ``__post_init__`` checks run, raising as they do).
    """
    instance = config() if isinstance(config, type) else config
    changes: dict[str, dict] = {}
    for item in tunables(instance, prefix):
        if item.name in values:
            value = values[item.name]
            if isinstance(item.default, tuple):
                value = tuple(value)
            changes[item.path] = value
    return _replace(instance, changes, ())


def _replace(instance: Any, changes: dict, path: tuple[str, ...]) -> Any:
    updates = {}
    for field in dataclasses.fields(instance):
        value = getattr(instance, field.name)
        here = path + (field.name,)
        if dataclasses.is_dataclass(value):
            if any(key[:len(here)] == here for key in changes):
                updates[field.name] = _replace(value, changes, here)
        elif here in changes:
            updates[field.name] = changes[here]
    return dataclasses.replace(instance, **updates) if updates else instance
