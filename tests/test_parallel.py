"""Sharding the run axis over devices, and ``--max-parallel`` groups, change no numbers.

Each host device count runs in a fresh process, because XLA's host device count is fixed when
JAX starts (``XLA_FLAGS=--xla_force_host_platform_device_count=N``): one process of 4 devices
trains on all 4 (alone and 2 at a time) and on a mesh of one of them (the reference: every run
on a single device), one process of 3 devices on its 3, beside it.
"""

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

# conftest's tiny sweep (sweep_toml) with 3 seeds, SB3's network and the arms baseline and
# new_setting+action_penalty: 6 runs, which 3 and 4 devices share out differently.
SHAPE = dict(seeds=3, hidden=None, arms="penalty")

# ``python -m aero_jax.sweep``'s main once per (name, extra arguments) in one process. A name
# ending in ``@1`` trains on a mesh of the first device alone (parallel.run_mesh, which the runner
# and the CLI's layout read at each call): the 1-device reference, without the ~15 s start-up of
# a process of its own.
_DRIVER = """
import sys

import jax
import numpy as np
from jax.sharding import Mesh

from aero_jax.sweep import cli, parallel

toml, base, *jobs = sys.argv[1:]
for job in jobs:
    name, *extra = job.split()
    if name.endswith("@1"):
        parallel.run_mesh = lambda: Mesh(np.asarray(jax.devices()[:1]), ("runs",))
    code = cli.main([toml, "--out", f"{base}/{name}", *extra])
    if code != 0:
        sys.exit(f"{job}: exit {code}")
"""


def _launch(tmp_path: Path, devices: int, *jobs: str) -> dict:
    """The process (:func:`conftest.run_side_by_side`'s launch) of ``devices`` host devices that
    trains each job (``"NAME [ARGS]"``) in turn."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    return {"args": [sys.executable, "-c", _DRIVER, str(tmp_path / "p.toml"), str(tmp_path), *jobs], "env": env}


def _results(tmp_path: Path, done, devices: int, *jobs: str) -> dict:
    """NAME -> (metrics, the manifest's layout) of each job of the finished launch ``done``."""
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"{devices} x cpu" in done.stderr  # the process really had that many devices
    got = {}
    for job in jobs:
        name = job.split()[0]
        layout = json.loads((tmp_path / name / "manifest.json").read_text())["layout"]
        got[name] = dict(np.load(tmp_path / name / "metrics.npz")), layout
    return got


@pytest.fixture(scope="module")
def results(tmp_path_factory, sweep_toml, side_by_side):
    tmp = tmp_path_factory.mktemp("parallel")
    sweep_toml.write(tmp, name="p.toml", **SHAPE)
    # Two processes, side by side (each spends most of its time in XLA's single-threaded
    # compile): 4 devices, all 4, then 2 at a time, then the 1-device reference; 3 devices.
    processes = [(4, ("four", "groups --max-parallel 2", "one@1")), (3, ("three",))]
    done = side_by_side(*(_launch(tmp, devices, *jobs) for devices, jobs in processes))
    got = {}
    for finished, (devices, jobs) in zip(done, processes):
        got.update(_results(tmp, finished, devices, *jobs))
    # Each run really was spread as its name says: (devices, runs at once).
    want = {"one@1": (1, 6), "four": (4, 8), "groups": (4, 4), "three": (3, 6)}
    assert {name: (lay["devices"], lay["runs_at_once"]) for name, (_, lay) in got.items()} == want
    return {
        "1 device": got["one@1"][0],
        "4 devices": got["four"][0],  # 6 runs padded to 8 over 4 devices
        "4 devices, 2 at a time": got["groups"][0],  # 2 groups of 4, 1 run per device (2 padding runs)
        "3 devices": got["three"][0],  # 2 runs each, as on 4 devices, but no padding runs
    }


@pytest.mark.parametrize("other", ["4 devices", "4 devices, 2 at a time", "3 devices"])
@pytest.mark.slow
def test_same_results_on_one_device_and_on_several(results, other):
    a, b = results["1 device"], results[other]
    for key in ("deviation", "voltage", "train_policy_loss", "train_value_loss", "final_deviation", "generalization"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-6, err_msg=key)


@pytest.mark.slow
def test_the_same_share_per_device_gives_the_same_bits(results):
    # Each device runs the per-run program on its own share (parallel.per_device): neither the
    # device count nor the padding runs on the fourth device may change a single bit.
    a, b = results["3 devices"], results["4 devices"]
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize(
    "n_runs, cores, want",
    [
        (None, 2, 6),  # three per core
        (150, 2, 6),  # 25 runs each; 2, 3 and 5 devices also pad nothing, 6 has the smallest shares
        (300, 2, 6),
        (10, 2, 5),  # 2 each; 6 devices would pad to 12
        (7, 2, 4),  # 2 each, 1 padding run; 6 devices: 2 each but 5 padding runs
        (1, 2, 1),  # one device, not 6 devices of which 5 train copies
        (3, 2, 3),
        (150, 4, 10),  # 15 each: 150 run-slots, as 5 and 6 devices, but smaller shares
    ],
)
def test_default_host_devices_by_hand(n_runs, cores, want):
    from aero_jax.sweep import parallel

    assert parallel.default_host_devices(n_runs, cores=cores) == want


@pytest.mark.parametrize(
    "n_runs, cores, processes, accelerator, want",
    [
        (150, 2, 1, False, 150),  # cap 25 x 3 x 2 = 150: the study trains at once (6 devices of 25)
        (300, 2, 1, False, 150),  # two groups
        (151, 2, 1, False, 76),  # two groups, 76 and 75 (one padding run)
        (10, 2, 1, False, 10),
        (400, 4, 1, False, 200),  # cap 300: 2 groups
        (400, 2, 2, False, 200),  # two processes double the devices
        (1000, 2, 1, True, 1000),  # an accelerator takes them all
        (1, 2, 1, False, 1),
    ],
)
def test_default_runs_at_once_by_hand(n_runs, cores, processes, accelerator, want):
    from aero_jax.sweep import parallel

    assert parallel.default_runs_at_once(n_runs, cores, processes, accelerator) == want


GIB = 2**30


@pytest.mark.parametrize(
    "memory, n_steps, accelerator, devices, want_cap",
    [
        (24 * GIB, 2048, False, 6, (12 - 1) * 1024 // 3),  # this machine: (12 GiB - 1 GiB) / 3 MiB = 3754
        (4 * GIB, 2048, False, 6, (2 - 1) * 1024 // 3),  # a 4 GiB host: 341 runs
        (4 * GIB, 4096, False, 6, (2 - 1) * 1024 // 6),  # rollouts twice as long: half as many
        (GIB, 2048, False, 1, 1),  # not even the process fits: one at a time
        (80 * GIB, 2048, True, 1, 40 * 1024 // 3),  # one 80 GiB accelerator: half of it, no host base
        (16 * GIB, 2048, True, 4, 4 * (8 * 1024 // 3)),  # four 16 GiB accelerators
        (None, 2048, False, 6, None),  # unknown memory: no cap
    ],
)
def test_memory_cap_by_hand(memory, n_steps, accelerator, devices, want_cap):
    from aero_jax.sweep import parallel

    cap = parallel.memory_runs_cap(memory, parallel.run_bytes(n_steps), devices, accelerator)
    assert cap == want_cap


@pytest.mark.parametrize(
    "n_runs, cores, accelerator, memory_cap, want",
    [
        (600, 2, True, 341, 300),  # an accelerator that holds 341: two equal groups of 300
        (600, 8, False, 341, 300),  # an 8-core host (core cap 600) with 4 GiB: two groups of 300
        (600, 2, False, 341, 150),  # a 2-core host with 4 GiB: the core cap (150) binds first
        (150, 2, False, 3754, 150),  # this machine: memory does not bind
        (10, 2, True, 1, 1),
    ],
)
def test_runs_that_do_not_fit_in_memory_train_in_equal_groups(n_runs, cores, accelerator, memory_cap, want):
    from aero_jax.sweep import parallel

    assert parallel.default_runs_at_once(n_runs, cores, 1, accelerator, memory_cap=memory_cap) == want


def test_a_small_machine_plans_its_sweep_in_groups(monkeypatch, tmp_path, sweep_toml):
    """The plan of a 4-run sweep on a host whose memory fits 2 runs: 2 groups of 2."""
    import jax

    from aero_jax.sweep import parallel, runner
    from aero_jax.sweep import spec as sweep_config

    monkeypatch.setattr(
        parallel,
        "machine_memory_bytes",
        lambda accelerator=False: int((parallel.BASE_BYTES + 2.5 * parallel.RUN_BYTES) / parallel.MEMORY_SHARE),
    )
    spec = sweep_config.build(str(sweep_toml.write(tmp_path)))
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("runs",))
    p = runner.plan(spec, mesh)
    assert (p.group, p.n_groups, p.layout["runs_at_once"]) == (2, 2, 2)


def test_planned_runs_from_the_toml_alone(tmp_path):
    from aero_jax.sweep import spec as sweep_config

    assert sweep_config.planned_runs("ablations") == 15 * 10
    assert sweep_config.planned_runs("ablations", seeds=2) == 30
    assert sweep_config.planned_runs("ablations", arms=["baseline", "new_setting"]) == 20
    (tmp_path / "bad.toml").write_text("[sweep\n")
    assert sweep_config.planned_runs(str(tmp_path / "bad.toml")) is None  # load() explains it
