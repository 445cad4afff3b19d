"""Fixtures shared across the test packages."""

from tests.fixtures.raycluster import ray_cluster
from tests.fixtures.robot_venv import robot_venv

__all__ = ["ray_cluster", "robot_venv"]
