"""Builds that must succeed where their tools exist: a failed build fails the suite.

The C kernels' tests skip when the kernels are unavailable, and the ROS interface tests skip
when tf2_msgs / vision_msgs are not importable, so that a machine without a compiler (or with
``SCAFUSION_NATIVE=0``) still runs the rest. On a machine that has the tools, those skips would
hide a broken build behind the fallback: these tests fail instead.
"""
import os
import shutil

import pytest

from msg_adapters import pointcloud2
from scafusion_core.models import sparse_native
from scafusion_ros import coverage

NATIVE_OFF = os.environ.get('SCAFUSION_NATIVE', '') == '0'
HAVE_CC = shutil.which('cc') is not None


@pytest.mark.skipif(NATIVE_OFF or not HAVE_CC,
                    reason='SCAFUSION_NATIVE=0 or no C compiler: the fallback paths are meant')
def test_c_kernels_build_where_a_compiler_exists():
    assert sparse_native.available(), f'sparse kernels failed to build: ' \
        f'{sparse_native.load_error()}'
    assert pointcloud2.native_decoder_available(), \
        f'PointCloud2 decoder failed to build: {pointcloud2.native_decoder_error()}'
    assert coverage.native_coverage_available(), \
        f'hazard map coverage passes failed to build: {coverage.native_coverage_error()}'


@pytest.mark.skipif(not (shutil.which('cmake') and HAVE_CC and shutil.which('c++')),
                    reason='no cmake / C / C++ compiler: tools/build_interfaces.sh exits 3')
def test_ros_interfaces_built_where_cmake_and_compilers_exist():
    import importlib
    for mod in ('tf2_msgs.msg', 'vision_msgs.msg'):
        importlib.import_module(mod)      # ImportError = the interface build did not land
