"""Session-wide test setup: one persistent XLA compilation cache for this test session, Python's
own SIGINT handler, and XLA_FLAGS as the session began for every test.

Many tests compile the same small programs again: every launch of ``python -m aero_jax.sweep``
in a subprocess (a stop and its resume, each of several processes) and in-process runs of the
same tiny sweep shapes. JAX's persistent cache (``JAX_COMPILATION_CACHE_DIR``, inherited by the
subprocesses) stores each executable, keyed by the program, its devices and XLA's flags, so a
second launch loads it instead (here: a tiny sweep 36 s -> 14 s, metrics bit-identical; what a
cached launch still spends is Python: imports ~5 s, tracing ~8 s, the outputs ~4 s). The
directory is new for each session and removed after it, so nothing carries over between runs;
a cache given by the environment is left alone.
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="aero_jax_test_xla_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
# JAX stores only executables that took over a second to compile (its default); the tests'
# programs are small, and many of them (an evaluation, one PPO update, the host's policy step)
# compile in less and are compiled again by each test and each subprocess that builds them anew.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

# A shell that starts pytest in the background without job control (``cmd &`` in a script)
# starts it with SIGINT ignored, and Python then keeps SIG_IGN instead of installing its
# KeyboardInterrupt handler. The Ctrl-C tests (test_hardware_stop, test_hardware_cli) test the
# commands under a terminal's Ctrl-C, so the session starts from Python's own handler.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


# ---- the process environment and subprocesses -------------------------------------------------

import subprocess  # noqa: E402 - this section's own imports
from concurrent.futures import ThreadPoolExecutor  # noqa: E402

import pytest  # noqa: E402

_XLA_FLAGS = os.environ.get("XLA_FLAGS")


@pytest.fixture(autouse=True)
def _xla_flags_as_the_session_began():
    """XLA_FLAGS as the session began, before each test (after its session and module fixtures)
    and after it. An in-process run of a command (``aero_jax.sweep``'s, ``aero_jax.tune``'s or
    the benchmark's main; ``parallel.configure_host_devices``) writes its host device count into
    ``os.environ["XLA_FLAGS"]``; this process's JAX has started and ignores it, but every later
    subprocess inherited it (a benchmark worker asked for 2 devices got test_distributed's 4)."""

    def restore():
        if _XLA_FLAGS is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = _XLA_FLAGS

    restore()
    yield
    restore()


def run_side_by_side(*launches: dict) -> list[subprocess.CompletedProcess]:
    """``subprocess.run(**launch)`` of each launch (``args``, ``env``, ...; output captured as
    text unless the launch says otherwise), as many at once as there are cores (at least 2):
    independent processes that spend most of their time single-threaded (imports, tracing, XLA's
    compile) take the time of the longest, not of all. The results in the order given."""

    def one(launch: dict) -> subprocess.CompletedProcess:
        return subprocess.run(**{"capture_output": True, "text": True, **launch})

    with ThreadPoolExecutor(max(2, min(len(launches), os.cpu_count() or 1))) as pool:
        return list(pool.map(one, launches))


@pytest.fixture(scope="session")
def side_by_side():
    """:func:`run_side_by_side`: independent subprocesses, as many at once as there are cores."""
    return run_side_by_side


# ---- sweep fixtures --------------------------------------------------------------------------
# The tiny sweeps of test_sweep*.py, test_distributed.py and test_parallel.py: one TOML layout,
# one writer. Each file keeps its own shapes (keywords of ``sweep_toml.text``); the defaults are
# the shapes of ``tiny_sweep_run``, trained once per session. The persistent cache above holds
# each compiled program, so files (and subprocesses) that share shapes share its compile.

from dataclasses import dataclass  # noqa: E402 - this section's own imports
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

_ARMS = {
    "ab": """
[arms.a]
preset = "baseline"

[arms.b]
preset = "new_setting+action_penalty"
reference = "a"
""",
    "norm": """
[arms.baseline]
preset = "baseline"

[arms."baseline+norm"]
preset = "baseline"
reference = "baseline"
overrides = { normalize_observation = true, normalize_action = true }
""",
    "penalty": """
[arms.baseline]
preset = "baseline"

[arms."new_setting+action_penalty"]
preset = "new_setting+action_penalty"
reference = "baseline"
""",
}

_REFERENCE_ROW = """
[[reference_rows]]
arm = "LQI (model-based)"
deviation_mean = 2.42
voltage_mean = 4.15
source = "python -m aero_jax.classical"
"""

_TABLES = ("table.csv", "table.md", "table.tex")


class SweepToml:
    """The tiny sweep files: ``text(**shape)`` is the TOML, ``write(dir, text=None, name, **shape)`` a file."""

    @staticmethod
    def text(
        *,
        seeds: int = 2,
        total_timesteps: int = 4096,
        eval_freq: int = 2048,
        chunk_iterations: int | None = 1,
        hidden: tuple[int, ...] | None = (8, 8),
        arms: str = "ab",
        extra: str = "",
    ) -> str:
        """``[sweep]`` (``chunk_iterations=None``: left out), ``[ppo] hidden`` (``None``: no ``[ppo]``
        table, SB3's 64 x 64), the arms (``"ab"``: a baseline, b new_setting+action_penalty against a;
        ``"norm"``: baseline, baseline+norm; ``"penalty"``: baseline, new_setting+action_penalty; or
        ``[arms...]`` tables as text), then ``extra``."""
        text = f"\n[sweep]\nseeds = {seeds}\ntotal_timesteps = {total_timesteps}\neval_freq = {eval_freq}\n"
        if chunk_iterations is not None:
            text += f"chunk_iterations = {chunk_iterations}\n"
        if hidden is not None:
            text += f"\n[ppo]\nhidden = [{', '.join(map(str, hidden))}]\n"
        return text + _ARMS.get(arms, arms) + extra

    def write(self, directory: Path, text: str | bytes | None = None, name: str = "s.toml", **shape) -> Path:
        """``text`` (str or bytes; default ``self.text(**shape)``) as ``directory/name``."""
        path = Path(directory) / name
        text = self.text(**shape) if text is None else text
        path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
        return path


@pytest.fixture(scope="session")
def sweep_toml() -> SweepToml:
    return SweepToml()


@dataclass(frozen=True)
class TinySweepRun:
    toml: Path  # the sweep file
    out: Path  # its finished output directory
    tables: dict  # table.csv|md|tex as the run wrote them: name -> bytes


@pytest.fixture(scope="session")
def tiny_sweep_run(tmp_path_factory, sweep_toml) -> TinySweepRun:
    """The tiny sweep (``sweep_toml.text()``'s shapes) plus one row that is not an arm (LQI,
    2.42 deg at 4.15 V), trained in-process once per session by ``python -m aero_jax.sweep``'s
    main. For test_sweep_faults (a clean run to compare with) and test_sweep_rerender; tests that
    change its files put them back."""
    from aero_jax.sweep import cli

    tmp = tmp_path_factory.mktemp("tiny_sweep")
    toml = sweep_toml.write(tmp, sweep_toml.text(extra=_REFERENCE_ROW), "tiny.toml")
    out = tmp / "out"
    assert cli.main([str(toml), "--out", str(out)]) == 0
    return TinySweepRun(toml, out, {name: (out / name).read_bytes() for name in _TABLES})


# ---- hardware twin fixtures ------------------------------------------------------------------
# The set-up the device-side tests share (test_hardware_*.py, test_excite.py, test_identify.py):
# an event sink that records, the twin, a tiny training set-up, the excitation run on the twin,
# a sweep output of random policies. aero_jax is imported inside the helpers: this file loads
# in every test session, and some tests set XLA's flags before JAX starts.

import math  # noqa: E402 - this section's own imports
import pathlib  # noqa: E402

import pytest  # noqa: E402


class RecordingEvents:
    """An event sink (``Device``'s ``events``) that records ``(event, fields)`` in ``log`` and
    raises ``fail_with`` for the events in ``fail_on`` (``"*"``: every event)."""

    def __init__(self, fail_on=(), fail_with=None):
        self.log, self.fail_on, self.fail_with = [], set(fail_on), fail_with

    def __call__(self, event, level=None, **fields):
        if self.fail_with is not None and (event in self.fail_on or "*" in self.fail_on):
            raise self.fail_with
        self.log.append((event, fields))


class HardwareTwin:
    """The helpers behind the ``twin`` fixture (stateless: one per session)."""

    SPEC = {"preset": "new_setting+action_penalty", "overrides": {}}
    """The formulation the training tests run."""

    events = RecordingEvents

    @staticmethod
    def plant(preset: str = "baseline"):
        """The nominal ``Aero2Params`` (every preset has the same plant)."""
        from aero_jax.task import env as env_lib

        return env_lib.make_params(preset).plant

    def sim(self, clock=None, plant=None, seed: int = 7, **config):
        """The twin (``SimBackend``) on ``plant`` (default nominal) with its own FakeClock unless
        ``clock`` is given and ``SimConfig(seed=seed, **config)``."""
        from aero_jax.hardware.realtime import FakeClock
        from aero_jax.hardware.sim import SimBackend, SimConfig

        return SimBackend(plant or self.plant(), clock or FakeClock(), SimConfig(seed=seed, **config))

    @staticmethod
    def safety(**fields):
        """``SafetyConfig(**fields)``; the excitation's is ``safety(max_voltage=24.0,
        pitch_limit=math.radians(55.0))`` (:meth:`excite`'s default)."""
        from aero_jax.hardware.safety import SafetyConfig

        return SafetyConfig(**fields)

    def train_setup(self, out, steps: int, resume: bool = False, eval_freq: int = 100_000, **fields):
        """A ``TrainSetup`` of :attr:`SPEC` with tiny PPO (rollouts of 64, batches of 16, 2 epochs,
        an evaluation every ``eval_freq`` steps), default safety and seed 1; ``fields`` override."""
        from aero_jax.hardware.train import TrainSetup
        from aero_jax.learner import ppo

        config = ppo.PPOConfig(n_steps=64, batch_size=16, n_epochs=2, eval_freq=eval_freq)
        return TrainSetup(
            **{
                "out": out,
                "steps": steps,
                "spec": self.SPEC,
                "config": config,
                "safety": self.safety(),
                "seed": 1,
                "resume": resume,
                **fields,
            }
        )

    def excite(self, out, cfg=None, sim_config=None, plant=None, safety=None, model=None, info=None):
        """``run_excite`` of ``cfg`` (default ``ExciteConfig()``) on the twin ``sim_config``
        (default ``SimConfig()``) of ``plant`` (default nominal) with a FakeClock into ``out``;
        ``(summary, backend)``. ``model``: the plant of the feed-forward (default ``plant``);
        ``info``: the backend record (default the twin's name and latency)."""
        from aero_jax.hardware.excite import ExciteConfig, run_excite
        from aero_jax.hardware.realtime import FakeClock
        from aero_jax.hardware.sim import SimBackend, SimConfig

        plant = plant or self.plant()
        sim_config = sim_config or SimConfig()
        clock = FakeClock()
        backend = SimBackend(plant, clock, sim_config)
        safety = safety or self.safety(max_voltage=24.0, pitch_limit=math.radians(55.0))
        info = {"name": "sim", "latency_s": sim_config.latency_s} if info is None else info
        summary = run_excite(backend, clock, safety, out, cfg or ExciteConfig(), model or plant, info)
        return summary, backend

    @staticmethod
    def rows(path) -> list[dict]:
        """The rows of a CSV log (``transitions.csv``) as dicts of strings."""
        import csv

        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))


@pytest.fixture(scope="session")
def twin() -> HardwareTwin:
    return HardwareTwin()


@pytest.fixture(scope="module")
def random_policy_sweep(tmp_path_factory) -> pathlib.Path:
    """A sweep output (``policy_files.save_policies``) of one arm, ``baseline``, and two seeds of
    random 64 x 64 policies."""
    import jax
    import numpy as np

    from aero_jax.learner import networks, policy_files

    shapes = jax.eval_shape(lambda k: networks.init_policy(k, (64, 64)), jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    stacked = jax.tree.map(lambda s: rng.normal(0, 0.1, (1, 2, *s.shape)).astype(np.float32), shapes)
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    policy_files.save_policies(
        out, stacked, ["baseline"], {"baseline": {"preset": "baseline"}}, n_seeds=2, hidden=(64, 64)
    )
    return out


# ---- end of hardware twin fixtures -----------------------------------------------------------


# ---- device fixtures -------------------------------------------------------------------------


@pytest.fixture
def ctrl_c_at_read():
    """``arm = ctrl_c_at_read(sim)`` makes the twin's ``read`` raise KeyboardInterrupt (a Ctrl-C
    where the device loop waits for its sample); ``arm(n)`` sets it to come ``n`` reads from
    now. The one injection of a Ctrl-C inside a period (test_hardware_stop, test_hardware_train)."""

    def install(sim):
        real_read, at = sim.read, {"read": None}

        def read():
            if at["read"] is not None and sim.n_reads >= at["read"]:
                raise KeyboardInterrupt
            return real_read()

        sim.read = read
        return lambda n: at.update(read=sim.n_reads + n)

    return install


@pytest.fixture
def tiny_train():
    """``tiny_train(out, *flags)``: ``python -m aero_jax.hardware train`` in this process on the
    twin without real time, 64 steps in one rollout of 64 (batches of 32, one epoch, no
    evaluation), ``flags`` after (a later ``--steps`` wins); its exit status. The one tiny device
    training of test_hardware_cli and test_hardware_round3."""
    from aero_jax.hardware.cli import main

    def run(out, *flags):
        return main(
            [
                "train",
                "--backend",
                "sim",
                "--no-realtime",
                "--steps",
                "64",
                "--n-steps",
                "64",
                "--batch-size",
                "32",
                "--n-epochs",
                "1",
                "--eval-freq",
                "100000",
                "--out",
                str(out),
                *flags,
            ]
        )

    return run


@pytest.fixture
def damage_newest_checkpoint():
    """``damage_newest_checkpoint(run_dir)`` flips one bit in the middle of the largest file (not
    ``checksums.json``) of the run's newest checkpoint, ``checkpoints/step_*``: the damage a
    ``--resume --fallback`` steps over (test_hardware_cli, test_hardware_round3)."""

    def damage(run_dir):
        newest = sorted((run_dir / "checkpoints").glob("step_*"))[-1]
        victim = max(
            (p for p in newest.rglob("*") if p.is_file() and p.name != "checksums.json"),
            key=lambda p: p.stat().st_size,
        )
        raw = bytearray(victim.read_bytes())
        raw[len(raw) // 2] ^= 0x01
        victim.write_bytes(bytes(raw))

    return damage


# ---- policy fixtures -------------------------------------------------------------------------


@pytest.fixture(scope="session")
def pd_policies():
    """``pd_policies(formulations, seeds, hidden, key_offset)``: ``[A, S, ...]`` actor-critic
    parameters that track the profile, with weights of a trained policy's order: SB3-initialised
    networks (scaled down, seeded ``key_offset + 10 a + s``) with a PD law written in, 60 V/rad on
    the tracking error r - theta (the first half of the hidden units) and 200 V per rad/step on
    the velocity (the second half, its input scaled by 10), each gain spread over its half's
    units of the head, in each formulation's own observation and action scaling. The one
    hand-built policy of test_export and test_policy_files."""
    import jax
    import numpy as np

    from aero_jax.learner import networks

    def build(formulations, seeds: int, hidden: tuple, key_offset: int = 0):
        half = hidden[0] // 2
        runs = []
        for a, f in enumerate(formulations):
            sa, sw = (f.pitch_scale, f.velocity_scale) if f.normalize_observation else (1.0, 1.0)
            gain = f.max_voltage if f.normalize_action else 1.0
            for s in range(seeds):
                p = jax.tree.map(np.array, networks.init_policy(jax.random.key(key_offset + 10 * a + s), hidden))
                actor = p["actor"]
                k0 = 0.05 * actor["Dense_0"]["kernel"]
                k0[:, :half] += np.array([[-sa], [0.0], [sa]])
                k0[:, half:] += np.array([[0.0], [-10.0 * sw], [0.0]])
                k1 = 0.05 * actor["Dense_1"]["kernel"] + np.eye(hidden[0], hidden[1])
                k2 = np.array([[60.0 / half]] * half + [[20.0 / half]] * half) / gain
                for name, k in (("Dense_0", k0), ("Dense_1", k1), ("Dense_2", k2)):
                    actor[name]["kernel"] = k.astype(np.float32)
                runs.append(p)
        stacked = jax.tree.map(lambda *x: np.stack(x), *runs)
        return jax.tree.map(lambda x: x.reshape((len(formulations), seeds) + x.shape[1:]), stacked)

    return build
