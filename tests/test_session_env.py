"""The test session's environment does not carry one test's XLA flags into the next (conftest's
``_xla_flags_as_the_session_began``): an in-process command's ``configure_host_devices`` wrote
its device count into ``os.environ`` and every later subprocess inherited it (a benchmark worker
asked for 2 devices trained on 4 after test_distributed). The two tests run in this order."""

import os

from aero_jax.sweep import parallel

_LEAKED = "--xla_force_host_platform_device_count=7"


def test_a_command_in_this_process_sets_its_host_devices():
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:  # the session's own count: nothing to write
        return
    parallel.configure_host_devices(7)
    assert _LEAKED in os.environ["XLA_FLAGS"]  # what an in-process sweep, tune or bench main does


def test_the_next_test_starts_from_the_sessions_flags():
    assert _LEAKED not in os.environ.get("XLA_FLAGS", "")
