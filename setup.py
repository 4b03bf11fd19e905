"""Packaging for SCAFusion: works with plain pip and with colcon (ament_python)."""
from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'scafusion_ros'

ROS_PINS = [
    'ros-rclpy==7.1.6',
    'ros-common-interfaces==5.3.6',
    'ros-rmw-fastrtps-cpp==8.4.3',
]
# ONNX deploy path (scafusion export --onnx, runtime onnxruntime)
ONNX = ['onnx==1.23.2', 'onnxruntime==1.32.0', 'onnxscript==0.7.2']
DEV = ONNX + [
    'pytest',
    'hypothesis',
    'flake8',
    'pydocstyle',
    'shapely',
    'ros-ament-flake8==0.17.3',
    'ros-ament-pep257==0.17.3',
]

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    package_data={
        'scafusion_ros': ['config/*.yaml', 'config/*.xml',
                          'csrc/*.c'],    # the hazard map's point passes, compiled on first use
        'msg_adapters': ['csrc/*.c'],   # the PointCloud2 decoder, compiled on first use
        'scafusion_core': ['weights/*.safetensors', 'weights/*.json', 'weights/*.md',
                           'models/csrc/*.c'],
    },
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        (os.path.join('share', PACKAGE, 'config'),
         glob('config/*.yaml') + glob('config/*.rviz') + glob('config/*.xml')),
        (os.path.join('share', PACKAGE, 'launch'), glob('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'torch==2.13.0',
        'numpy',
        'opencv-python-headless',
        'rosbags',
        'scipy',
        'spconv==2.3.8',
        'safetensors',
        'matplotlib',
    ],
    extras_require={'ros': ROS_PINS, 'dev': DEV, 'test': DEV, 'onnx': ONNX},
    zip_safe=False,
    maintainer='Lunar rover perception team',
    maintainer_email='perception@lunar-rover.example',
    description='SCAFusion camera + LiDAR 3D hazard detection for ROS 2 Jazzy.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'scafusion = scafusion_core.cli:main',
            'scafusion_node = scafusion_ros.node_main:entry',
        ],
    },
)
