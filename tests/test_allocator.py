"""b23d.allocator: glibc's thresholds are raised once, and a user's own MALLOC_* settings win."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CHECK = "from b23d.allocator import tune_allocator as t; print(t(), t())"


def _run(env: dict[str, str]) -> str:
    done = subprocess.run([sys.executable, "-c", CHECK], env=env, capture_output=True, text=True, check=True)
    return done.stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_once_on_glibc():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    assert _run(env) == "True True"  # cached: the second call changes nothing


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_users_malloc_settings_are_left_alone():
    assert _run({**os.environ, "MALLOC_TRIM_THRESHOLD_": "0"}) == "False False"
