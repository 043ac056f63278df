"""Node parameters: specs, params files, descriptors; refusals with clear messages."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.nodes import params

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def _file_values(name: str) -> dict[str, object]:
    data = yaml.safe_load((CONFIG / name).read_text())
    return dict(data['/**']['ros__parameters'])


def test_default_yaml_holds_every_parameter_at_its_default() -> None:
    values = _file_values('default.yaml')
    assert set(values) == set(params.SPEC_BY_NAME)
    for name, value in values.items():
        assert params.SPEC_BY_NAME[name].check(value) == params.SPEC_BY_NAME[name].default, name


def test_rc250_is_the_papers_platform() -> None:
    values = _file_values('rc250.yaml')
    acc = params.AcceleratorNodeParams.from_values(values).shared
    assert (acc.pes, acc.buffer, acc.banks, acc.clock_mhz, acc.precision, acc.rate_hz) == \
        (4, 8, 4, 70.0, 'float32', 14.0)
    cfg = acc.accelerator_config()
    assert cfg.clock_hz == 70e6 and cfg.word_bytes == 4


def test_both_nodes_accept_one_file() -> None:
    values = _file_values('default.yaml')
    for role, cls in ((params.SOFTCORE, params.SoftcoreNodeParams),
                      (params.ACCELERATOR, params.AcceleratorNodeParams)):
        mine = {k: v for k, v in values.items() if k in {s.name for s in params.specs_for(role)}}
        cls.from_values(mine)  # type: ignore[attr-defined]


def test_interface_defaults() -> None:
    s = params.SharedParams()
    assert (s.sensor_x, s.sensor_y, s.sensor_yaw, s.init_x, s.init_y, s.init_yaw) == (0.0,) * 6
    assert s.init_pos_std == 0.001 and s.init_yaw_std == 0.001
    assert (s.map_frame, s.odom_frame, s.base_frame) == ('map', 'odom', 'base_link')
    sc = params.SoftcoreNodeParams().softcore_config()
    assert sc.max_range == math.inf  # max_range 0 means unbounded


@pytest.mark.parametrize(('values', 'match'), [
    ({'range_std': -1.0}, r'range_std must be in \[1e-06, 100.0\], not -1.0'),
    ({'pes': 0}, r'pes must be in \[1, 64\], not 0'),
    ({'precision': 'float16'}, r"precision must be one of \['float32', 'float64'\], not "
                               r"'float16'"),
    ({'pes': 2.5}, r'pes must be an integer, not 2.5'),
    ({'autostart': 1}, r'autostart must be a bool, not 1'),
    ({'tentative_hits': 4, 'tentative_window': 2}, r'tentative_window must be >= '
                                                   r'tentative_hits = 4, not 2'),
    ({'map_period_s': 1.0}, r"parameters must be among .* not \['map_period_s'\]"),
])
def test_typed_config_refuses(values: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        params.SoftcoreNodeParams.from_values(values)


def test_int_accepted_for_float() -> None:
    assert params.SoftcoreNodeParams.from_values({'sensor_x': 1}).shared.sensor_x == 1.0


# -- the ROS side --------------------------------------------------------------------------
@pytest.fixture
def context(ros_domain: int):
    import rclpy
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _node(context, overrides: dict[str, object], cls: str = 'softcore'):
    if cls == 'softcore':
        from ekf_fpga_slam.nodes.softcore_node import SoftcoreNode as C
    else:
        from ekf_fpga_slam.nodes.accelerator_node import AcceleratorNode as C
    return C(context=context, parameter_overrides=[Parameter(k, value=v)
                                                   for k, v in overrides.items()])


@pytest.mark.ros
@pytest.mark.parametrize(('cls', 'overrides', 'error', 'match'), [
    ('softcore', {'range_std': -1.0}, InvalidParameterValueException,
     r'range_std out of range Min: 1e-06, Max: 100.0, value: -1.0'),
    ('softcore', {'landmark_noise_density': 2.0}, InvalidParameterValueException,
     r'landmark_noise_density out of range Min: 0.0, Max: 1.0, value: 2.0'),
    ('accelerator', {'pes': 100}, InvalidParameterValueException,
     r'pes out of range. Min: 1, Max: 64, value: 100'),
    ('accelerator', {'backend': 'gpu'}, InvalidParameterValueException,
     r"backend must be one of \['emulate', 'host'\], not 'gpu'"),
    ('softcore', {'bearing_std': 'wide'}, InvalidParameterValueException,
     r"bearing_std must be a number, not 'wide'"),
    ('accelerator', {'capacity': 20.0}, InvalidParameterTypeException, r'capacity'),
])
def test_node_refuses_out_of_range_override(context, cls, overrides, error, match) -> None:
    with pytest.raises(error, match=match):
        _node(context, overrides, cls)


@pytest.mark.ros
def test_node_tolerates_the_other_nodes_parameters_and_refuses_at_runtime(context) -> None:
    node = _node(context, {'map_period_s': 3.0, 'markers_max': 5, 'sensor_x': 1,
                           'autostart': False})
    try:
        assert not node.has_parameter('map_period_s')
        assert node.get_parameter('sensor_x').value == 1
        assert not node.is_active
        d = node.describe_parameter('range_std')
        assert d.floating_point_range[0].from_value == 1e-6 and d.description
        assert node.describe_parameter('input_depth').read_only
        # only what it reads: the accelerator's configuration is not the soft-core's
        assert not node.has_parameter('pes') and not node.has_parameter('rate_hz')
        res = node.set_parameters([Parameter('range_std', value=-2.0)])[0]
        assert not res.successful and 'out of range' in res.reason
        res = node.set_parameters([Parameter('input_depth', value=8)])[0]
        assert not res.successful and 'read-only' in res.reason
        res = node.set_parameters([Parameter('range_std', value=0.3)])[0]
        assert res.successful
        # autostart false: configure by hand, the new value is read then.
        node.trigger_configure()
        assert node.config is not None and node.config.shared.range_std == 0.3
        assert node.config.shared.sensor_x == 1.0
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_use_sim_time_is_available(context) -> None:
    node = _node(context, {'use_sim_time': True}, 'accelerator')
    try:
        assert node.get_parameter('use_sim_time').value is True
        assert not node.has_parameter('range_std') and not node.has_parameter('sensor_x')
        assert node.has_parameter('pes') and node.has_parameter('init_x')
        assert node.is_active
    finally:
        node.destroy_node()
