"""Setup for the ekf_fpga_slam ament_python package."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'ekf_fpga_slam'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/bags/demo', glob('bags/demo/*')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ekf_fpga_slam developers',
    maintainer_email='dev@ekf-fpga-slam.invalid',
    description='EKF-SLAM with an emulated FPGA accelerator (ROS 2 Jazzy).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'softcore_node = ekf_fpga_slam.nodes.softcore_node:main',
            'accelerator_node = ekf_fpga_slam.nodes.accelerator_node:main',
            'landmark_extractor_node = ekf_fpga_slam.nodes.landmark_extractor_node:main',
            'ekf-fpga-slam = ekf_fpga_slam.cli:main',
        ],
    },
)
