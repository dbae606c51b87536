"""uppnet-infer's process limits glibc's malloc arenas (uppnet_runtime.malloc_arenas), unless the
user's environment already chose."""

import platform
import subprocess
import sys

import pytest

from uppnet_runtime.malloc_arenas import limit_malloc_arenas

CALL = "from uppnet_runtime.malloc_arenas import limit_malloc_arenas as f; print(f())"


def test_the_users_setting_wins(monkeypatch):
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert limit_malloc_arenas() is False


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_glibc_takes_the_limit():
    env = {"PATH": "/usr/bin:/bin"}
    done = subprocess.run([sys.executable, "-c", CALL], capture_output=True, text=True, env=env,
                          check=True)
    assert done.stdout.strip() == "True"
    env["MALLOC_ARENA_MAX"] = "2"
    done = subprocess.run([sys.executable, "-c", CALL], capture_output=True, text=True, env=env,
                          check=True)
    assert done.stdout.strip() == "False"
