"""MURF stand-ins for the worker-death test (importable by spawned worker processes)."""
import os
import signal
from dataclasses import dataclass


@dataclass
class QuickMURF:
    model: str = "quick"
    value: int = 0

    def run(self):
        return self.value


@dataclass
class DyingMURF(QuickMURF):
    def run(self):
        os.kill(os.getpid(), signal.SIGKILL)
