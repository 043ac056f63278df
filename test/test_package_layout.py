"""The ament_python layout: package.xml, setup.cfg, and what `colcon build` installs."""
from __future__ import annotations

import ast
import configparser
import xml.etree.ElementTree as ET
from pathlib import Path

from conftest import REPO

SCRIPTS = ('softcore_node', 'accelerator_node', 'ekf-fpga-slam')


def test_package_xml_is_format_3_ament_python_with_the_runtime_deps():
    root = ET.parse(REPO / 'package.xml').getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'ekf_fpga_slam'
    assert root.findtext('export/build_type') == 'ament_python'
    deps = {e.text for e in root.findall('exec_depend')}
    for dep in ('rclpy', 'std_msgs', 'geometry_msgs', 'nav_msgs', 'sensor_msgs',
                'visualization_msgs', 'diagnostic_msgs', 'python3-numpy', 'rcl_interfaces',
                'launch_ros', 'ament_index_python', 'lifecycle_msgs', 'std_srvs'):
        assert dep in deps, f'package.xml must exec_depend on {dep}'


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser()
    cfg.read(REPO / 'setup.cfg')
    assert cfg['develop']['script_dir'] == '$base/lib/ekf_fpga_slam'
    assert cfg['install']['install_scripts'] == '$base/lib/ekf_fpga_slam'
    assert (REPO / 'resource' / 'ekf_fpga_slam').is_file()


def test_colcon_build_gives_the_ros_layout(colcon_install: Path):
    pkg = colcon_install / 'ekf_fpga_slam'
    for script in SCRIPTS:
        path = pkg / 'lib' / 'ekf_fpga_slam' / script
        assert path.is_file(), f'{path} missing'
        assert path.stat().st_mode & 0o111, f'{path} not executable'
    marker = pkg / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'ekf_fpga_slam'
    assert marker.is_file()
    share = pkg / 'share' / 'ekf_fpga_slam'
    assert (share / 'package.xml').is_file()
    for sub, pattern in (('config', '*.yaml'), ('launch', '*.launch.py')):
        installed = sorted(p.name for p in (share / sub).glob(pattern))
        expected = sorted(p.name for p in (REPO / sub).glob(pattern))
        assert expected, f'the repository has no {sub}/{pattern}'
        assert installed == expected
    site = next((pkg / 'lib').glob('python3*/site-packages'))
    assert (site / 'ekf_fpga_slam' / 'cli.py').is_file()
    assert (site / 'msg_adapters' / '__init__.py').is_file()


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_library_packages_do_not_import_the_benchmarks():
    """Only bench/ itself and the command modules (cli.py, paper.py) may import bench/.

    Seen to fail on the tree before bench/ was a package (accelerator/paper.py imported it).
    """
    pkg = REPO / 'ekf_fpga_slam'
    commands = {pkg / 'cli.py', pkg / 'paper.py'}
    offenders = [str(p.relative_to(REPO)) for p in sorted(pkg.rglob('*.py'))
                 if (pkg / 'bench') not in p.parents and p not in commands
                 and any(m == 'ekf_fpga_slam.bench' or m.startswith('ekf_fpga_slam.bench.')
                         for m in _imported_modules(p))]
    assert offenders == []
