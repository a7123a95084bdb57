"""Plan batches sharded over a Mesh of 4 (forced host) devices stay sharded."""

import os
import pathlib
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_sharded_batches_stay_sharded_and_equal_unsharded():
    script = pathlib.Path(__file__).with_name("_sharding_script.py")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "sharding ok" in proc.stdout
