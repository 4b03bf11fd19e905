"""Conversions between ROS 2 messages and numpy; no rclpy or torch import needed.

Every function accepts rclpy message objects and ``rosbags``-deserialised messages alike (they
share field names), never mutates its input, and raises ``ValueError`` on malformed input.
"""
from msg_adapters.detections import Detections

__all__ = ['Detections']
