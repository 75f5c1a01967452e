"""Parameters as data: the tunable metadata, the one declaring helper, and the docs made from it.

The README's tables, the nodes' declarations and ``config/stereo_mocap.yaml`` all come from
(or are checked against) the config dataclasses' field metadata, so none can drift.
"""

import importlib
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from test_node_hints_person import _flat

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tracking.lk_tracker import TrackerConfig
from stereo_mocap.core.tunables import tunable, tunables, with_values
from stereo_mocap.nodes import parameter_tables
from stereo_mocap.nodes.parameters import InvalidParameterError, declare_config
from stereo_mocap.ros.graph import local_ros_environment, pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]
NODE_CLASSES = {'stereo_source': 'StereoSource', 'lk_tracker': 'LkTracker',
                'triangulator': 'Triangulator', 'skeleton_solver': 'SkeletonSolver',
                'recorder': 'Recorder'}
# The parameters file's deliberate departures from the code's defaults.
YAML_DEPARTURES = {'stereo_source': {'min_camera_info_subscribers', 'wait_for_topics'},
                   'triangulator': {'sync_buffer_size'}}


@dataclass(frozen=True)
class _Inner:
    gain: float = tunable(2.0, 'a gain', '', 0.0, 10.0)
    internal: int = 7          # no metadata: not a parameter


@dataclass(frozen=True)
class _Outer:
    size: int = tunable(5, 'a size', 'px', 1, 9, step=2)
    mode: str = tunable('a', 'a mode', choices=('a', 'b'))
    pair: tuple[float, float] = tunable((1.0, 2.0), 'two numbers', 'm')
    old_name: float = tunable(0.5, 'renamed', 's', 0.0, 1.0, name='legacy_name')
    inner: _Inner = field(default_factory=_Inner)

    def __post_init__(self):
        if self.inner.gain > 5 and self.mode == 'b':
            raise StereoMocapError('mode b needs gain <= 5')


def test_tunables_walk_nested_configs_and_build_them_back():
    items = {item.name: item for item in tunables(_Outer, 'x.')}
    assert list(items) == ['x.size', 'x.mode', 'x.pair', 'legacy_name', 'x.inner.gain']
    assert items['x.inner.gain'].path == ('inner', 'gain')
    assert items['x.size'].allowed == 'odd integers 1 to 9' and items['x.mode'].allowed == 'a, b'
    assert items['x.pair'].meaning() == 'two numbers, m'
    built = with_values(_Outer, {'x.size': 7, 'x.pair': [3.0, 4.0], 'legacy_name': 0.25,
                                 'x.inner.gain': 4.0}, 'x.')
    assert built == _Outer(size=7, pair=(3.0, 4.0), old_name=0.25, inner=_Inner(gain=4.0))
    assert with_values(_Outer, {}, 'x.') == _Outer()
    with pytest.raises(StereoMocapError, match='gain <= 5'):     # the config's own checks run
        with_values(_Outer, {'x.mode': 'b', 'x.inner.gain': 6.0}, 'x.')
    with pytest.raises(ValueError, match='both ends'):
        tunable(1.0, 'half a range', low=0.0)


@pytest.mark.parametrize('override, message', [
    (Parameter('size', value=4), 'size:=4 is out of range: odd integers 1 to 9 (a size, px)'),
    (Parameter('size', value=11), 'size:=11 is out of range: odd integers 1 to 9'),
    (Parameter('inner.gain', value=-1.0), 'inner.gain:=-1.0 is out of range: 0 to 10 (a gain)'),
    (Parameter('inner.gain', value=3), 'inner.gain:=3 has the wrong type: expected a number '
                                       'with a decimal point'),
    (Parameter('mode', value='c'), "mode:='c' is not one of a, b (a mode)"),
])
def test_declare_config_refuses_bad_values_in_one_line(context, override, message):
    from rclpy.node import Node

    node = Node('tunable_test', context=context, parameter_overrides=[override])
    try:
        with pytest.raises(InvalidParameterError) as caught:
            declare_config(node, _Outer)
        assert str(caught.value) == message or str(caught.value).startswith(message)
        # Both what rclpy raises for a bad override and what the nodes raise for bad config.
        assert isinstance(caught.value, ParameterException | StereoMocapError)
    finally:
        node.destroy_node()


def test_declare_config_reads_values_and_describes_them(context):
    from rclpy.node import Node

    node = Node('tunable_test', context=context, parameter_overrides=[
        Parameter('size', value=3), Parameter('pair', value=[5.0, 6.0]),
        Parameter('inner.gain', value=1.5)])
    try:
        config = declare_config(node, _Outer)
        assert config == _Outer(size=3, pair=(5.0, 6.0), inner=_Inner(gain=1.5))
        size = node.describe_parameter('size')
        assert size.read_only and size.description == 'a size, px'
        assert (size.integer_range[0].from_value, size.integer_range[0].to_value,
                size.integer_range[0].step) == (1, 9, 2)
        assert node.describe_parameter('mode').additional_constraints == 'one of: a, b'
        assert node.describe_parameter('inner.gain').floating_point_range[0].to_value == 10.0
        assert not node.has_parameter('inner.internal')
    finally:
        node.destroy_node()


def test_detector_settings_reach_the_tracker(context):
    from stereo_mocap.nodes.lk_tracker import LkTracker

    node = LkTracker(context=context, parameter_overrides=[
        Parameter('detector.threshold', value=90.0),
        Parameter('detector.threshold_mode', value='local'),
        Parameter('detector.min_area_px', value=3.0)])
    try:
        detector = node._tracker.config.detector
        assert (detector.threshold, detector.threshold_mode, detector.min_area_px) == (
            90.0, 'local', 3.0)
        assert detector.max_area_px == TrackerConfig().detector.max_area_px
    finally:
        node.destroy_node()
    with pytest.raises(StereoMocapError, match='max_area_px'):   # DetectorConfig's own check
        LkTracker(context=context, parameter_overrides=[
            Parameter('detector.min_area_px', value=50.0),
            Parameter('detector.max_area_px', value=20.0)])


def test_each_node_declares_exactly_its_listed_configs(context, tmp_path):
    extra = {'recorder': [Parameter('topics', value=['/a']),
                          Parameter('output', value=str(tmp_path / 'bag'))]}
    for name, cls in NODE_CLASSES.items():
        module = importlib.import_module(f'stereo_mocap.nodes.{name}')
        node = getattr(module, cls)(context=context, parameter_overrides=extra.get(name, []))
        overridden = {p.name for p in extra.get(name, [])}
        try:
            declared = {p for p in node._parameters if not p.startswith('qos_overrides.')
                        and p not in ('use_sim_time', 'start_type_description_service')}
            listed = [item.name for item in parameter_tables.node_parameters(name)]
            assert len(listed) == len(set(listed)), f'{name}: a parameter listed twice'
            assert declared == set(listed), (name, declared ^ set(listed))
            for item in parameter_tables.node_parameters(name):
                if item.default != () and item.name not in overridden:
                    value = node.get_parameter(item.name).value
                    default = list(item.default) if isinstance(item.default, tuple) \
                        else item.default
                    assert list(value) == default if isinstance(default, list) else \
                        value == default, (name, item.name)
        finally:
            node.destroy_node()


def test_the_readme_tables_are_the_metadata():
    text = (REPO_ROOT / 'README.md').read_text()
    start = text.index(parameter_tables.BEGIN)
    end = text.index(parameter_tables.END) + len(parameter_tables.END)
    assert text[start:end] == parameter_tables.readme_tables(), (
        'README parameter tables are stale: run python -m stereo_mocap.nodes.parameter_tables '
        'README.md')
    for name in NODE_CLASSES:
        assert f'#### {name}' in text[start:end]


@pytest.mark.parametrize('node', ['stereo_source', 'lk_tracker', 'triangulator',
                                  'skeleton_solver'])
def test_the_parameters_file_lists_every_parameter_with_its_default(node):
    text = (REPO_ROOT / 'config' / 'stereo_mocap.yaml').read_text()
    listed = _flat(yaml.safe_load(text)[f'/**/{node}']['ros__parameters'])
    # The skeleton tracker's parameters are listed commented out (test_node_hints_person).
    items = {item.name: item for item in parameter_tables.node_parameters(node)
             if not item.name.startswith('skeleton.')}
    # A parameter without a default (the world pose) may be described in a comment instead.
    unset = {name for name, item in items.items() if item.default == () and name not in listed}
    assert all(name in text for name in unset), unset
    assert sorted(set(items) - set(listed) - unset) == [], 'config/stereo_mocap.yaml lacks these'
    assert sorted(set(listed) - set(items)) == [], 'config/stereo_mocap.yaml lists unknown ones'
    for name, value in listed.items():
        default = items[name].default
        if name in YAML_DEPARTURES.get(node, ()):
            continue
        if isinstance(default, float):
            assert isinstance(value, float) and math.isclose(value, default, rel_tol=1e-12), name
        elif isinstance(default, tuple):
            assert tuple(value) == default, name
        else:
            assert type(value) is type(default) and value == default, name


def test_an_out_of_range_value_is_one_fatal_line_and_exit_1(tmp_path):
    env = local_ros_environment(tmp_path, pick_domain_id())
    result = subprocess.run(
        [sys.executable, '-m', 'stereo_mocap.nodes.lk_tracker', '--ros-args',
         '-p', 'detector.threshold:=300.0'],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    lines = [line for line in output.splitlines() if 'detector.threshold' in line]
    assert len(lines) == 1 and '[FATAL]' in lines[0], output
    assert 'detector.threshold:=300.0 is out of range: 0 to 254' in lines[0], output
    assert 'Traceback' not in output, output


# Fields of the nodes' configs that are deliberately not parameters.
INTERNAL_FIELDS = {'HintGateConfig.max_pending'}


def test_every_field_of_a_nodes_config_is_a_parameter_or_named_internal():
    # tunables() skips a field without metadata: without this, a new field would silently
    # be no parameter (the docstring scrape this replaced exposed every field).
    import dataclasses

    def fields_without_metadata(config) -> list[str]:
        out = []
        for item in dataclasses.fields(config):
            value = getattr(config, item.name)
            if dataclasses.is_dataclass(value):
                out += fields_without_metadata(value)
            elif 'tunable' not in item.metadata:
                out.append(f'{type(config).__name__}.{item.name}')
        return out

    missing = {name for configs in parameter_tables.NODE_CONFIGS.values()
               for config, _ in configs for name in fields_without_metadata(config())}
    assert missing == INTERNAL_FIELDS, missing ^ INTERNAL_FIELDS
