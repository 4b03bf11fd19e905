"""Fixtures shared by the test modules."""
import os

import pytest


@pytest.fixture(scope='module')
def ros_context():
    """An rclpy context with the shipped parameter file, one per test module (DDS tests)."""
    rclpy = pytest.importorskip('rclpy')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    from scafusion_ros import params as P
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', P.default_config_path()])
    yield ctx
    rclpy.shutdown(context=ctx)
