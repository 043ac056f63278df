"""Node parameters: params files, descriptors; refusals with clear messages (the table's
own checks are in test_params.py)."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter

from ekf_fpga_slam import parameters as pt
from ekf_fpga_slam.parameters import P, Values

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def _file_values(name: str) -> dict[str, object]:
    data = yaml.safe_load((CONFIG / name).read_text())
    return dict(data['/**']['ros__parameters'])


def test_default_yaml_is_generated_and_holds_every_parameter_at_its_default() -> None:
    """config/default.yaml is the table's (make docs writes it): no second declaration."""
    assert (CONFIG / 'default.yaml').read_text() == pt.default_yaml(), 'run make docs'
    values = _file_values('default.yaml')
    assert set(values) == set(pt.SPEC_BY_NAME)
    for name, value in values.items():
        assert pt.SPEC_BY_NAME[name].check(value) == pt.SPEC_BY_NAME[name].default, name


def test_rc250_is_the_papers_platform() -> None:
    acc = Values(pt.only(_file_values('rc250.yaml'), pt.ACCELERATOR), pt.ACCELERATOR)
    assert (acc[P.pes], acc[P.buffer], acc[P.banks], acc[P.clock_mhz], acc[P.precision],
            acc[P.rate_hz]) == (4, 8, 4, 70.0, 'float32', 14.0)
    cfg = pt.accelerator_config(acc)
    assert cfg.clock_hz == 70e6 and cfg.word_bytes == 4


def test_both_nodes_accept_one_file() -> None:
    values = _file_values('default.yaml')
    pt.softcore_config(Values(pt.only(values, pt.SOFTCORE), pt.SOFTCORE))
    pt.accelerator_config(Values(pt.only(values, pt.ACCELERATOR), pt.ACCELERATOR))


def test_interface_defaults() -> None:
    s = Values()
    assert (s[P.sensor_x], s[P.sensor_y], s[P.sensor_yaw], s[P.init_x], s[P.init_y],
            s[P.init_yaw]) == (0.0,) * 6
    assert s[P.init_pos_std] == 0.001 and s[P.init_yaw_std] == 0.001
    assert (s[P.map_frame], s[P.odom_frame], s[P.base_frame]) == ('map', 'odom', 'base_link')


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
        assert node.config is not None and node.config[P.range_std] == 0.3
        assert node.config[P.sensor_x] == 1.0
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
