"""Shared test configuration.

Hypothesis deadlines are off: the first example of many tests triggers a Numba compile (seconds on
a fresh machine), and timing is not what these tests assert. The machines are shared and noisy.
"""

from hypothesis import settings

settings.register_profile("itbot", deadline=None)
settings.load_profile("itbot")
