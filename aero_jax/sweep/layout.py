"""The training program's layout on a CPU host, chosen by measurement: ``--layout``.

A layout is how one process trains its runs: how many XLA host devices split them (1-4 per
core), whether each device compiles its own share (``per-device``, ``jax.shard_map``) or XLA's
SPMD partitioner splits one program (``partitioner``), and optionally bf16 hidden-layer dots.
Which is fastest depends on the CPU (an Intel Xeon with AMX and an AMD EPYC without it ranked
them differently, issue 36), so, as FFTW's wisdom and ATLAS do, ``--layout auto`` times the
candidates on the study's own chunk program once and remembers the choice:

* the candidates (:func:`candidates`) each compile the sweep's program for its first group in a
  worker process of their own (XLA reads the device count once per process); the workers
  alive at once fit in the memory rule (:data:`aero_jax.sweep.parallel.MEMORY_SHARE` of the
  machine); then :data:`ROUNDS` interleaved rounds time one iteration of each (A B C, A B C,
  ...) and the least median of the seconds per iteration of all the runs wins if it beat the
  default in every round (else the default stays: rows the rounds cannot tell apart keep the
  default's numbers);
* the choice is cached per CPU model, core count, run count, runs at once, jax/jaxlib version
  and program (the sweep file's text and every option that changes the compiled program) in
  ``$XDG_CACHE_HOME/aero_jax/layouts.json`` (``~/.cache/aero_jax``; :func:`cache_path`);
* only a study large enough calibrates (:func:`worth_calibrating`: the calibration must cost
  at most a few percent of it); tests, the smoke sweep and small studies train on
  :func:`default_layout`, today's rule (three host devices per core, per-device program), and
  so do their numbers;
* ``--layout fixed:DEVICES[,partitioner][,bf16]`` pins one, ``--layout default`` the rule
  without measuring, ``--layout auto:bf16`` lets the bf16 dots compete (they change the
  numbers, so only on request, and only where the CPU has native bf16: :func:`native_bf16`);
* a ``--resume`` trains on the layout its checkpoint (or finished manifest) records
  (:func:`recorded_layout`), whatever ``--layout`` says: a layout changes float summation,
  so the numbers are bit-identical for a given layout, not across layouts.

The layout's record (``Plan.layout`` in :mod:`aero_jax.sweep.runner`: ``devices``,
``runs_at_once``, and ``program`` only where it is the partitioner, so that the hash of every
study trained before this module stays the same; bf16 is the PPO config's ``precision``) is
part of the configuration hash and of the manifest.

No JAX in this module's top level: the layout is chosen before this process's JAX starts.
The user's guide: ``docs/performance.md``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from aero_jax.sweep import parallel

PROGRAMS = ("per-device", "partitioner")
ROUNDS = 3
"""Interleaved rounds of the calibration (each times one iteration of every candidate)."""
MIN_RUN_ITERATIONS = 60_000
"""A study below this many run-iterations (runs x PPO iterations) trains on the default layout
without calibrating: the calibration (the candidates' compilations, about 1 minute, and
:data:`ROUNDS` x candidates iterations) must stay within a few percent of the study. The
paper's study (150 runs x 489 iterations = 73,350) calibrates; a 3-arm x 10-seed study does
not."""
MIN_ITERATIONS_PER_CALIBRATION_ITERATION = 25
"""...and the study's group-iterations must be at least this many times the calibration's
(at most 4 % of the training, less the compilations)."""
MAX_SHARE = 0.05
"""The calibration stops timing further rounds once it has cost this share of the study."""
CACHE_FILE = "layouts.json"
DEFAULT_RULE = "the default rule (a study too small to calibrate a layout for)"
"""The reason :func:`choose` gives for the default layout where it measured nothing."""


class LayoutError(ValueError):
    """A ``--layout`` that cannot be used; one line naming the option and the valid choices."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """One way to train a process's runs (see the module docstring)."""

    devices: int
    program: str = "per-device"
    bf16: bool = False

    @property
    def per_device(self) -> bool:
        return self.program == "per-device"

    def spec(self) -> str:
        """The ``--layout fixed:...`` that pins this layout."""
        return "fixed:" + ",".join(
            [str(self.devices)] + (["partitioner"] if not self.per_device else []) + (["bf16"] if self.bf16 else [])
        )


@dataclasses.dataclass(frozen=True)
class Request:
    """A parsed ``--layout``: ``mode`` is ``auto``, ``default`` or ``fixed`` (then ``fixed``)."""

    mode: str
    bf16: bool = False
    fixed: Layout | None = None


def parse(text: str, cores: int | None = None) -> Request:
    """``--layout`` as a :class:`Request`; :class:`LayoutError` (one line) for anything else."""
    cores = cores or os.cpu_count() or 1
    valid = (
        "valid: auto, auto:bf16, default, fixed:DEVICES[,partitioner][,bf16] "
        f"(DEVICES 1-{8 * cores}, e.g. fixed:{3 * cores})"
    )
    t = text.strip()
    if t in ("auto", "auto:bf16"):
        return Request("auto", bf16=t.endswith("bf16"))
    if t == "default":
        return Request("default")
    if t.startswith("fixed:"):
        parts = [p.strip() for p in t[len("fixed:") :].split(",")]
        extra = set(parts[1:])
        if (
            parts[0].isdigit()
            and 1 <= int(parts[0]) <= 8 * cores
            and extra <= {"partitioner", "bf16"}
            and len(extra) == len(parts) - 1
        ):
            return Request(
                "fixed",
                fixed=Layout(int(parts[0]), "partitioner" if "partitioner" in extra else "per-device", "bf16" in extra),
            )
    raise LayoutError(f"--layout {text!r}: {valid}")


def default_layout(runs_per_process: int) -> Layout:
    """Today's rule: :func:`aero_jax.sweep.parallel.default_host_devices`, per-device, f32."""
    return Layout(parallel.default_host_devices(runs_per_process))


def native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether the CPU computes bf16 dots natively (``avx512_bf16`` or ``amx_bf16`` in
    ``/proc/cpuinfo``'s flags)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return bool(flags & {"avx512_bf16", "amx_bf16"})


def candidates(runs_at_once: int, cores: int | None = None, bf16: bool = False) -> list[Layout]:
    """The layouts ``--layout auto`` times for ``runs_at_once`` runs: the default first, then
    one to four host devices per core with a per-device program (no more devices than runs:
    the rest would train padding), XLA's partitioner at two per core (the fastest row on the
    AMD machine of issue 36), and with ``bf16`` the default's device count with bf16 dots."""
    cores = cores or os.cpu_count() or 1
    out = [default_layout(runs_at_once)]
    out += [Layout(k * cores) for k in range(1, 5) if k * cores <= runs_at_once]
    if 2 * cores <= runs_at_once:
        out.append(Layout(2 * cores, "partitioner"))
    if bf16:
        out.append(dataclasses.replace(out[0], bf16=True))
    return list(dict.fromkeys(out))


def worth_calibrating(n_runs: int, n_iterations: int, n_groups: int, n_candidates: int, rounds: int = ROUNDS) -> bool:
    """Whether a study of ``n_runs`` x ``n_iterations`` (``n_groups`` groups) is large enough
    for the calibration to cost at most a few percent (:data:`MIN_RUN_ITERATIONS`,
    :data:`MIN_ITERATIONS_PER_CALIBRATION_ITERATION`)."""
    return (
        n_runs * n_iterations >= MIN_RUN_ITERATIONS
        and n_groups * n_iterations >= MIN_ITERATIONS_PER_CALIBRATION_ITERATION * rounds * n_candidates
    )


# --------------------------------------------------------------------------------------
# The cache
# --------------------------------------------------------------------------------------


def cache_path(env=None) -> Path:
    """``$XDG_CACHE_HOME/aero_jax/layouts.json``, or ``~/.cache/aero_jax/layouts.json``."""
    env = os.environ if env is None else env
    base = env.get("XDG_CACHE_HOME") or str(Path(env.get("HOME") or Path.home()) / ".cache")
    return Path(base) / "aero_jax" / CACHE_FILE


def _cache_key(n_runs: int, runs_at_once: int, program: dict, bf16: bool) -> dict:
    """What a cached choice holds for: the CPU, its cores, the runs, the JAX version, the program."""
    import jax
    import jaxlib

    from aero_jax.store import provenance

    return {
        "cpu": provenance.cpu_model(),
        "cores": os.cpu_count(),
        "runs": n_runs,
        "runs_at_once": runs_at_once,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "bf16_allowed": bool(bf16),
        "program_sha256": hashlib.sha256(json.dumps(program, sort_keys=True).encode()).hexdigest()[:16],
    }


def _key_id(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _read_cache(path: Path) -> dict:
    """The cache's entries; a missing or unreadable cache is empty (it is only a cache)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def cached(key: dict, path: Path | None = None) -> dict | None:
    """The cached entry (``{"layout": "fixed:...", "key": ..., "timings": ...}``) for ``key``, or None."""
    entry = _read_cache(path or cache_path()).get(_key_id(key))
    if not isinstance(entry, dict) or entry.get("key") != key:
        return None
    try:
        parse(entry["layout"])
    except (LayoutError, KeyError, TypeError, AttributeError):
        return None
    return entry


def store(key: dict, entry: dict, path: Path | None = None) -> None:
    """Remember ``entry`` for ``key`` (atomically; a cache that cannot be written is reported
    and skipped: the study does not depend on it)."""
    from aero_jax.store.files import atomic_write_text

    path = path or cache_path()
    data = _read_cache(path)
    data[_key_id(key)] = {**entry, "key": key}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
    except OSError as err:
        print(
            f"warning: the layout cache {path} cannot be written ({err.strerror or err}); the choice is not remembered",
            file=sys.stderr,
        )


# --------------------------------------------------------------------------------------
# What a resume trains on
# --------------------------------------------------------------------------------------


def recorded_layout(out: Path) -> tuple[Layout, int] | None:
    """``(layout, runs_at_once)`` that ``out``'s checkpoint (``checkpoint/latest.json``) or
    finished manifest records, or None where neither does (a fresh directory)."""
    for path in (out / "checkpoint" / "latest.json", out / "manifest.json"):
        try:
            parts = json.loads(path.read_text()).get("hash_parts") or {}
            rec, ppo = parts.get("layout"), parts.get("ppo") or {}
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(rec, dict) and isinstance(rec.get("devices"), int) and isinstance(rec.get("runs_at_once"), int):
            program = rec.get("program", "per-device")
            if program not in PROGRAMS:
                continue
            return Layout(rec["devices"], program, ppo.get("precision") == "bf16"), rec["runs_at_once"]
    return None


# --------------------------------------------------------------------------------------
# The calibration
# --------------------------------------------------------------------------------------


def _planned(args) -> tuple[str, int, int, Path, int] | None:
    """``(name, n_steps, iterations, path, total_timesteps)`` of the sweep ``args`` name, from
    its TOML and the options alone (no JAX), or None where the file does not parse (the sweep's
    own checks report it)."""
    from aero_jax.config import ConfigError, read_toml
    from aero_jax.sweep import spec as sweep_config

    try:
        path = sweep_config.resolve(args.sweep)
        raw = read_toml(path)
        sets = dict(s.split("=", 1) for s in args.set if "=" in s)
        n_steps = int(sets.get("n_steps", (raw.get("ppo") or {}).get("n_steps", 2048)))
        total = int(args.steps or (raw.get("sweep") or {}).get("total_timesteps", 1_000_000))
    except (ConfigError, OSError, ValueError, TypeError, AttributeError):
        return None
    return path.name.removesuffix(".toml"), n_steps, -(-total // max(n_steps, 1)), path, total


def _program(args) -> dict:
    """What of the sweep's options and files changes its compiled program (not its length)."""
    from aero_jax.sweep import spec as sweep_config

    def text(path):
        try:
            return Path(path).read_text() if path else None
        except OSError:
            return str(path)

    return {
        "sweep": text(sweep_config.resolve(args.sweep)),
        "arms": args.arms,
        "set": sorted(s for s in args.set if not s.startswith(("total_timesteps=", "n_iterations="))),
        "plant": text(args.plant),
        "randomize_from": text(args.randomize_from),
        "randomize_k": args.randomize_k,
    }


def choose(args, runs: int | None, log=None) -> tuple[Layout, str]:
    """The layout this process trains on, and in words why: a resume's recorded one, a fixed
    one, the default rule (``--layout default``, or a study too small to calibrate: the reason
    is then :data:`DEFAULT_RULE`), a cached choice, or a new calibration (``args``: the sweep
    command's parsed options, ``runs`` the planned run count). Raises :class:`LayoutError`."""
    req = parse(args.layout)
    planned = _planned(args)
    if args.resume and planned is not None:
        rec = recorded_layout(args.out or Path("results") / planned[0])
        if rec is not None:
            return rec[0], "the layout its checkpoint records"
    if req.mode == "fixed":
        return req.fixed, "--layout " + req.fixed.spec()
    if not runs:
        return Layout(parallel.default_host_devices()), DEFAULT_RULE
    at_once = min(args.max_parallel or parallel.default_runs_at_once(runs), runs)
    default = default_layout(at_once)
    if req.mode == "default":
        return default, "--layout default"
    bf16 = req.bf16 and native_bf16()
    if req.bf16 and not bf16:
        print(
            "note: --layout auto:bf16: this CPU has no native bf16 dots (avx512_bf16/amx_bf16); bf16 is not "
            "a candidate",
            file=sys.stderr,
        )
    layouts = candidates(at_once, bf16=bf16)
    groups = -(-runs // at_once)
    if planned is None or not worth_calibrating(runs, planned[2], groups, len(layouts)):
        return default, DEFAULT_RULE
    key = _cache_key(runs, at_once, _program(args), bf16)
    hit = cached(key)
    if hit is not None:
        return parse(hit["layout"]).fixed, f"the layout calibrated on {hit.get('when', '?')} ({cache_path()})"
    from aero_jax.sweep import runner  # importing it starts no JAX backend

    # A sweep the machine cannot hold is refused before its candidates compile in workers (each
    # would refuse it with a traceback): the same line the sweep gives without calibrating.
    refusal = runner.memory_refusal(planned[3], planned[4], groups * at_once, planned[2])
    if refusal is not None:
        raise LayoutError(refusal)
    if log:
        log(
            f"calibrating the layout: {len(layouts)} candidates x {ROUNDS} rounds of one iteration "
            f"({', '.join(lay.spec() for lay in layouts)})"
        )
    result = calibrate(build_options(args), layouts, at_once, groups, planned[1], log=log, n_iterations=planned[2])
    store(key, result)
    return (parse(result["layout"]).fixed, f"calibrated now in {result['wall_s']:.0f} s, cached in {cache_path()}")


def _worker_bytes(runs_at_once: int, n_steps: int) -> int:
    return parallel.BASE_BYTES + runs_at_once * parallel.run_bytes(n_steps)


def _batches(layouts: list[Layout], runs_at_once: int, n_steps: int) -> list[list[Layout]]:
    """The candidates in groups whose workers fit in the memory rule together (at least one each)."""
    memory = parallel.machine_memory_bytes()
    fit = (
        len(layouts)
        if not memory
        else max(1, int(parallel.MEMORY_SHARE * memory // _worker_bytes(runs_at_once, n_steps)))
    )
    return [layouts[i : i + fit] for i in range(0, len(layouts), fit)]


BUILD_OPTIONS = ("sweep", "arms", "seeds", "steps", "set", "plant", "randomize_from", "randomize_k")
"""The sweep command's options that say which sweep is trained (:func:`build_sweep`)."""


def build_options(args) -> dict:
    """:data:`BUILD_OPTIONS` of the sweep command's parsed ``args``, as JSON values."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in ((k, getattr(args, k)) for k in BUILD_OPTIONS)}


def build_sweep(options: dict):
    """The resolved sweep of :func:`build_options` (the command's, and the calibration workers')."""
    from aero_jax.sweep import spec as sweep_config

    o = options
    return sweep_config.build(
        o["sweep"],
        arms=o["arms"].split(",") if o["arms"] is not None else None,
        seeds=o["seeds"],
        steps=o["steps"],
        sets=o["set"],
        plant_file=o["plant"],
        randomize_from=o["randomize_from"],
        randomize_k=o["randomize_k"],
    )


class _Worker:
    """A calibration worker: one process, one layout, compiled once, timed on request."""

    def __init__(self, options: dict, layout: Layout, runs_at_once: int):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        self.layout = layout
        spec = json.dumps({"options": options, "layout": layout.spec(), "runs_at_once": runs_at_once})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "aero_jax.sweep.layout", "--worker", spec],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read()[-2000:]
            raise RuntimeError(f"the calibration worker of {self.layout.spec()} stopped: {err.strip()}")
        return json.loads(line)

    def time_one(self) -> float:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        return float(self.read()["s"])

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def calibrate(
    options: dict,
    layouts: list[Layout],
    runs_at_once: int,
    n_groups: int,
    n_steps: int,
    rounds: int = ROUNDS,
    log=None,
    n_iterations: int | None = None,
) -> dict:
    """Time ``layouts`` on the sweep of ``options`` (:func:`build_options`): ``{"layout":
    the fastest's spec, "timings": {spec: [s per iteration of all runs, per round]}, "compile_s":
    {spec: s}, "wall_s": the calibration's wall time}``. With ``n_iterations`` (the study's),
    rounds after the first stop once the calibration has cost :data:`MAX_SHARE` of the study's
    time at the fastest median so far (a busy machine compiles slowly)."""
    t_start = time.time()
    timings, compile_s = {}, {}
    stopped = False
    for batch in _batches(layouts, runs_at_once, n_steps):
        workers = [_Worker(options, lay, runs_at_once) for lay in batch]
        try:
            for w in workers:  # they compile side by side; the timing starts when all are ready
                compile_s[w.layout.spec()] = float(w.read()["compile_s"])
            for r in range(rounds):
                if (
                    r > 0
                    and n_iterations
                    and time.time() - t_start
                    > MAX_SHARE * n_iterations * min(statistics.median(v) for v in timings.values())
                ):
                    stopped = True
                    break
                for w in workers:
                    s = n_groups * w.time_one()
                    timings.setdefault(w.layout.spec(), []).append(s)
                    if log:
                        log(f"layout {w.layout.spec()}: {s:.3f} s per iteration (round {r + 1}/{rounds})")
        finally:
            for w in workers:
                w.close()
    medians = {spec: statistics.median(v) for spec, v in timings.items()}
    best = min(medians, key=medians.get)
    default = layouts[0].spec()
    if best != default and default in timings:
        # Keep the default (and its numbers) unless the fastest beat it in every paired round: a
        # lower median alone may be the machine's drift (with 3 rounds this is the paired ratio's
        # 95 % bootstrap interval excluding 1, aero_jax.tools.bench_stats).
        if not all(d > b for d, b in zip(timings[default], timings[best])):
            best = default
    return {
        "layout": best,
        "timings": timings,
        "compile_s": compile_s,
        "wall_s": time.time() - t_start,
        "rounds": rounds,
        "stopped_early": stopped,
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _worker_main(spec_json: str) -> int:
    """``--worker``: build the sweep of the options, compile its chunk program (one iteration) for
    the first group on this layout, print ``{"compile_s"}``, then one ``{"s"}`` per ``go``."""
    spec = json.loads(spec_json)
    lay = parse(spec["layout"]).fixed
    parallel.configure_host_devices(lay.devices)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from aero_jax.sweep import runner

    options = spec["options"]
    if lay.bf16:
        options = {**options, "set": [*options["set"], "precision=bf16"]}
    sweep = build_sweep(options)
    mesh = parallel.run_mesh()
    p = runner.plan(sweep, mesh, spec["runs_at_once"])
    rows = lambda tree: runner._pad_runs(jax.tree.map(lambda x: np.asarray(x)[: p.group], tree), p.group)  # noqa: E731
    env_g = parallel.shard_runs(rows(sweep.run_env_params()), mesh)
    ppo_g = parallel.shard_runs(rows(sweep.per_run_ppo), mesh)
    keys = parallel.shard_runs(rows(runner.run_keys(sweep)), mesh)
    state = runner.make_init_fn(sweep.config, mesh)(env_g, keys, ppo_g)
    t0 = time.time()
    chunk = (
        runner.make_chunk_fn(sweep.config, 1, mesh, per_device=lay.per_device)
        .lower(env_g, state, jnp.int32(0), ppo_g)
        .compile()
    )
    print(json.dumps({"compile_s": time.time() - t0}), flush=True)
    iteration = 0
    for line in sys.stdin:
        if line.strip() != "go":
            break
        t0 = time.perf_counter()
        state, m = chunk(env_g, state, jnp.int32(iteration % sweep.config.n_iterations), ppo_g)
        jax.block_until_ready((state, m))
        print(json.dumps({"s": time.perf_counter() - t0}), flush=True)
        iteration += 1
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        sys.exit(_worker_main(sys.argv[2]))
    print(
        "usage: python -m aero_jax.sweep.layout --worker JSON (the calibration's worker; "
        "use python -m aero_jax.sweep --layout)",
        file=sys.stderr,
    )
    sys.exit(2)
