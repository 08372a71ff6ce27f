"""Shared settings of the property-based and fuzz tests (tests/test_fuzz_*.py).

Each property runs twice: a short default variant (a few seconds, part of every CI run) and a
``soak`` run with many more examples (``make soak``, not in ``make test``). The default variant
is derandomized (the same examples every run: a CI result depends on the commit, not on luck);
the soak is not, so every soak explores new inputs. ``IMPACT_FUZZ_SOAK=<n>`` sets the soaks'
example count (an overnight run).
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

__all__ = ["quick", "soak"]

_SUPPRESS = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]


def quick(max_examples: int) -> settings:
    """The default CI variant: `max_examples`, no per-example deadline (shared, loaded CPUs)."""
    return settings(max_examples=max_examples, deadline=None, suppress_health_check=_SUPPRESS, derandomize=True)


def soak(max_examples: int) -> settings:
    """The `soak` variant: `max_examples` (or ``IMPACT_FUZZ_SOAK``), no deadline."""
    n = int(os.environ.get("IMPACT_FUZZ_SOAK", max_examples))
    return settings(max_examples=n, deadline=None, suppress_health_check=_SUPPRESS)
