"""Hypothesis profiles for the property tests, chosen with ``HYPOTHESIS_PROFILE``.

- ``ci`` (the default): derandomised, no example database. The examples are a function of
  the test's source and of the Hypothesis version (pinned in the ``test`` extra), so every
  machine runs the same examples and a failure reproduces on every run.
- ``wide``: random examples, 20 times as many, saved failures replayed from ``.hypothesis/``:
  a wider search for bugs, e.g. ``HYPOTHESIS_PROFILE=wide python -m pytest
  tests/test_dual_properties.py``. It prints a reproduction blob for any failure it finds.

Tests size their own searches as ``examples(n)`` (n at ``ci``, 20 n at ``wide``).
"""

from __future__ import annotations

import os

import pytest
import torch
from hypothesis import HealthCheck, settings

from pireps_torch.threads import set_helper_threads

_COMMON = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow]}
settings.register_profile("ci", derandomize=True, database=None, max_examples=100, **_COMMON)
settings.register_profile("wide", derandomize=False, max_examples=2000, print_blob=True, **_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="module")
def one_math_thread():
    """One intra-op thread for a module of tiny problems: they run fastest so, and a loaded
    machine cannot stall them (``pytestmark = pytest.mark.usefixtures("one_math_thread")``)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def no_helper_threads_after():
    """No helper threads left from one test to the next (a run with ``threads=auto`` starts
    them process-wide, as `torch.set_num_threads` sets torch's threads)."""
    yield
    set_helper_threads(0)
