"""configure_cpu (sc3jax.configure): the one explicit place that sets XLA_FLAGS; a flag the
user set wins. conftest.py calls it before any JAX computation."""

import os

import pytest

import sc3jax
from sc3jax.configure import CPU_FLAGS, YNN_OFF


def test_suite_runs_configured():
    """The whole suite runs with the flags, so a jaxlib that did not know one (XLA aborts
    on an unknown flag) fails every test."""
    flags = os.environ["XLA_FLAGS"].split()
    assert "--xla_cpu_multi_thread_eigen=false" in flags
    assert YNN_OFF in flags


def test_adds_its_flags_once(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert sc3jax.configure_cpu() == " ".join(CPU_FLAGS)
    assert sc3jax.configure_cpu() == " ".join(CPU_FLAGS)  # idempotent
    flags = sc3jax.configure_cpu(devices=4).split()
    assert flags == [*CPU_FLAGS, "--xla_force_host_platform_device_count=4"]
    assert os.environ["XLA_FLAGS"].split() == flags


def test_user_flags_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true --xla_dump_to=/tmp/x")
    flags = sc3jax.configure_cpu(devices=2).split()
    assert flags == ["--xla_cpu_multi_thread_eigen=true", "--xla_dump_to=/tmp/x", YNN_OFF,
                     "--xla_force_host_platform_device_count=2"]  # fmt: skip
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
    assert "--xla_force_host_platform_device_count=8" in sc3jax.configure_cpu(devices=2)
    assert "device_count=2" not in os.environ["XLA_FLAGS"]


@pytest.mark.parametrize("devices", [0, -1, 2.0, True, "4"])
def test_bad_device_count(monkeypatch, devices):
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.raises(ValueError, match="devices"):
        sc3jax.configure_cpu(devices=devices)


def test_no_module_sets_xla_flags_on_import(tmp_path):
    """Importing every sc3jax package leaves XLA_FLAGS alone (a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import os; import sc3jax, sc3jax.agents, sc3jax.evaluation.sweep, "
            "sc3jax.deploy.online, sc3jax.deploy.export, sc3jax.cli; "
            "print(os.environ.get('XLA_FLAGS', '<unset>'))")  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    assert out.stdout.strip() == "<unset>"
