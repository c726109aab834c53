"""Test helpers for this package and its users: a real server in a subprocess, the shared store suite.

``LiveServer`` needs nothing but the standard library and httpx; ``store_suite`` imports pytest.
"""

from tests.support.live import LiveServer

__all__ = ["LiveServer"]
