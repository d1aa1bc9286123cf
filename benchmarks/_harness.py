"""What the bus benchmarks share now lives in the library, skillbus.harness (the tests
use it too): services as processes in their own process groups, ready files, clean-up.
This module only re-exports it for scripts that still import ``_harness``."""

from __future__ import annotations

from skillbus.harness import ServiceError, Services, free_port, stop_processes

__all__ = ["Services", "ServiceError", "free_port", "stop_processes"]
