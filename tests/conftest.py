"""Test-suite configuration: hypothesis profiles.

``HYPOTHESIS_PROFILE=ci`` (set by .ci/run) draws the same examples on every run
(``derandomize=True``, no example database), so CI's verdict depends on the commit only; the
default profile, ``dev``, draws afresh on every local run (and keeps hypothesis's database of
failing examples in .hypothesis/), so local runs keep exploring.  A test's own ``@settings``
(max_examples, deadline) applies on top of either profile.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))
