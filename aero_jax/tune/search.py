"""The search loop: Optuna asks K trials, their K x S runs train as one sweep, Optuna is told.

A search's directory::

    search.json              the specification (refused on --resume if it changed)
    optuna.db                Optuna's study (SQLite, ``optuna.storages.RDBStorage``)
    batch_000/trials.json    the batch's trial numbers and parameters, written before training
    batch_000/batch_000.p0.toml   the batch as a sweep file: each trial one arm (one file per program)
    batch_000/p0/            that sweep's output (``python -m aero_jax.sweep``'s files and checkpoint)
    trials.csv, best.toml    every trial; the best configurations as a sweep to rerun at more seeds
    optimization_history.png, param_importances.png, parallel_coordinate.png   Optuna's own plots

Batch ``b`` asks with a sampler seeded from ``(sampler_seed, b)`` (:func:`sampler_for`): the
trials Optuna proposes depend only on the study's history, so a search that stopped and resumed
asks what an uninterrupted one asks. A batch with a ``trials.json`` is never asked again: a
finished one (its trials told) is skipped, a running one continues from its programs' checkpoints
(``run_sweep(resume=True)``) and tells those same trial numbers. Trials of a batch that differ
in a static field (``hidden``, ``n_steps``...) go to separate programs of that batch.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from aero_jax.config import ConfigError
from aero_jax.learner import policy_files
from aero_jax.store import files
from aero_jax.store.checkpointer import Checkpointer
from aero_jax.sweep import outputs as sweep_outputs
from aero_jax.sweep import runner
from aero_jax.sweep import spec as sweep_spec
from aero_jax.tune import objective
from aero_jax.tune import outputs as tune_outputs
from aero_jax.tune.batches import (  # noqa: F401 (search's public names)
    DB_FILE, TRIALS_FILE, _optuna, batch_dir, batch_records, batch_values, read_batch)
from aero_jax.tune.spec import TuneSpec, arm_name, differences, toml_key, toml_value

STUDY_NAME = "aero_jax.tune"
RECORD_FILE = "search.json"
LOCK_FILE = ".lock"


def sampler_for(spec: TuneSpec, batch: int):
    """The sampler that asks batch ``batch``'s trials, seeded from ``(sampler_seed, batch)``."""
    optuna = _optuna()
    seed = int(np.random.SeedSequence([spec.sampler_seed, batch]).generate_state(1)[0])
    if spec.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    # constant_liar: the trials asked together (still running) push the next ask elsewhere.
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=spec.startup_trials, multivariate=True,
                                      constant_liar=True)


def storage(out: Path):
    return _optuna().storages.RDBStorage(f"sqlite:///{(Path(out) / DB_FILE).resolve()}")


def load_study(out: Path, sampler=None, store=None):
    optuna = _optuna()
    return optuna.load_study(study_name=STUDY_NAME, storage=store or storage(out), sampler=sampler)


# --------------------------------------------------------------------------------------
# The directory
# --------------------------------------------------------------------------------------


def prepare_out(spec: TuneSpec, out: Path, resume: bool) -> str:
    """``"fresh"`` (``search.json`` written) or ``"resume"``; a ConfigError when ``out`` holds
    something else, a search of other settings, or (with ``resume``) nothing."""
    entries = [p for p in out.iterdir() if p.name != LOCK_FILE] if out.is_dir() else []
    record = out / RECORD_FILE
    if not entries:
        if resume:
            raise ConfigError(f"--out {out}: nothing to resume (no search there); drop --resume")
        files.atomic_write_json(record, {"spec_file": spec.path, "spec": spec.record,
                                         "optuna": _optuna().__version__})
        return "fresh"
    if not record.is_file():
        raise ConfigError(f"--out {out}: holds files that are not a search's; give --out a new or empty directory")
    if not resume:
        raise ConfigError(f"--out {out}: holds a search; pass --resume to continue it, or --out DIR to start another")
    old = files.read_json(record, "the search's record")
    diff = differences(old.get("spec", {}), spec.record)
    if diff:
        raise ConfigError(f"--out {out}: the search there has other settings ({'; '.join(diff[:3])}); only "
                          f"{', '.join(('trials', 'batches', 'best', 'best_seeds', 'best_seed_offset'))} may change "
                          f"on --resume: --out DIR for a new search")
    recorded = len(batch_records(out))
    if recorded > spec.n_batches:
        raise ConfigError(f"{spec.path}: [search] asks for {spec.n_trials} trials, but {out} holds "
                          f"{recorded * spec.trials_per_batch} already ({recorded} batches): give at least that many")
    if old.get("optuna") != _optuna().__version__:
        print(f"[tune {spec.name}] note: the search began with Optuna {old.get('optuna')}, this is "
              f"{_optuna().__version__}: its next samples may differ from an uninterrupted search's", file=sys.stderr)
    files.atomic_write_json(record, {**old, "spec": spec.record})
    return "resume"


# --------------------------------------------------------------------------------------
# One batch
# --------------------------------------------------------------------------------------


def _jsonable(v):
    return list(v) if isinstance(v, tuple) else v


def ask_batch(spec: TuneSpec, study, b: int) -> dict:
    """Ask ``trials_per_batch`` trials; the batch's record (trials and programs)."""
    dists = spec.distributions()
    static = [p.name for p in spec.static_params]
    entries, groups = [], {}
    for _ in range(spec.trials_per_batch):
        t = study.ask(dists)
        params = {p.name: _jsonable(p.decode(t.params[p.name])) for p in spec.space}
        entry = {"number": t.number, "arm": arm_name(spec, t.number), "params": params,
                 "optuna_params": dict(t.params)}
        entries.append(entry)
        groups.setdefault(json.dumps({k: params[k] for k in static}, sort_keys=True), []).append(entry)
    programs = []
    for j, (key, members) in enumerate(groups.items()):
        name = f"p{j}"
        for e in members:
            e["program"] = name
        programs.append({"name": name, "sweep": f"batch_{b:03d}.{name}.toml", "static": json.loads(key),
                         "arms": [e["arm"] for e in members]})
    return {"batch": b, "sampler": spec.sampler, "trials": entries, "programs": programs}


def program_toml(spec: TuneSpec, record: dict, program: dict) -> str:
    """The sweep file of one program of a batch: each trial an arm with its traced values."""
    b = record["batch"]
    members = [e for e in record["trials"] if e["program"] == program["name"]]
    numbers = [e["number"] for e in members]
    lines = [f"# Batch {b} of the search {spec.name} ({spec.path}), program {program['name']}, written by",
             "# python -m aero_jax.tune: each arm is one trial of the Optuna study in ../optuna.db.", "",
             "[sweep]",
             f"description = {toml_value(f'search {spec.name}, batch {b}, trials {numbers[0]}-{numbers[-1]}')}",
             f"seeds = {spec.seeds}", f"total_timesteps = {spec.total_timesteps}", f"eval_freq = {spec.eval_freq}",
             f"chunk_iterations = {spec.chunk_iterations}", f"seed_offset = {spec.seed_offset}", ""]
    fixed = {**spec.ppo, **program["static"]}
    if fixed:
        lines += ["[ppo]", *(f"{k} = {toml_value(v)}" for k, v in fixed.items()), ""]
    traced = [p.name for p in spec.traced_params]
    for e in members:
        lines += [f"[arms.{toml_key(e['arm'])}]", f"preset = {toml_value(spec.preset)}",
                  f"label = {toml_value('trial ' + str(e['number']))}"]
        if spec.overrides:
            lines.append(f"overrides = {toml_value(spec.overrides)}")
        if traced:
            lines.append(f"ppo = {toml_value({k: e['params'][k] for k in traced})}")
        lines.append("")
    return "\n".join(lines)


def write_batch(spec: TuneSpec, bdir: Path, record: dict) -> None:
    """The programs' sweep files, then ``trials.json`` (which marks the batch as asked)."""
    for program in record["programs"]:
        files.atomic_write_text(bdir / program["sweep"], program_toml(spec, record, program))
    files.atomic_write_json(bdir / TRIALS_FILE, record)


def check_batch(study, record: dict, bdir: Path) -> None:
    """The study holds the trials ``trials.json`` records, with those parameters."""
    by_number = {t.number: t for t in study.get_trials(deepcopy=False)}
    for e in record["trials"]:
        t = by_number.get(e["number"])
        if t is None or t.params != e["optuna_params"]:
            what = "lacks" if t is None else "holds other parameters for"
            raise ConfigError(f"{bdir / TRIALS_FILE}: the study in {DB_FILE} {what} trial {e['number']}; was "
                              f"{DB_FILE} replaced? Start the search again in a new --out")


def _running(study, numbers) -> list[int]:
    running = _optuna().trial.TrialState.RUNNING
    by_number = {t.number: t for t in study.get_trials(deepcopy=False)}
    return [n for n in numbers if by_number[n].state == running]


def fail_orphans(study, known: set[int], say) -> None:
    """Trials asked but recorded in no batch (the process died between the asks and
    ``trials.json``) are told failed: they were never trained."""
    running = _optuna().trial.TrialState.RUNNING
    for t in study.get_trials(deepcopy=False, states=(running,)):
        if t.number not in known:
            study.tell(t.number, state=_optuna().trial.TrialState.FAIL)
            say(f"trial {t.number} was asked but never recorded in a batch (an interruption): told failed")


def train_program(bdir: Path, program: dict, stop: int | None, max_parallel: int | None):
    """Train (or continue, or skip when finished) one program; ``(finished, chunks left of stop)``."""
    out = bdir / program["name"]
    if (out / sweep_outputs.MANIFEST).is_file():
        return True, stop
    resolved = sweep_spec.build(str(bdir / program["sweep"]))
    ckpt = Checkpointer(out / runner.CHECKPOINT_DIR)
    meta = ckpt.latest() if out.is_dir() else None
    if out.is_dir():
        files.remove_stale_temps(out, temp_dirs=(policy_files.STAGING_DIR,))
    before = len(meta.get("chunk_wall_s", [])) if meta else 0
    result = runner.run_sweep(resolved, out, resume=meta is not None, max_parallel=max_parallel,
                              stop_after_chunks=stop)
    if result is None:
        return False, 0
    sweep_outputs.write_outputs(result, out)
    ckpt.prune_to_latest()
    return True, None if stop is None else stop - (len(result.chunk_s) - before)


def tell_batch(spec: TuneSpec, study, bdir: Path, record: dict) -> None:
    """Tell Optuna each trial's objective (the mean over its seeds); a non-finite one fails the trial."""
    values = batch_values(spec, bdir, record)
    for n in _running(study, [e["number"] for e in record["trials"]]):
        value = objective.trial_value(values[n][spec.objective])
        if np.isfinite(value):
            study.tell(n, value)
        else:
            study.tell(n, state=_optuna().trial.TrialState.FAIL)


# --------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------


def run_search(spec: TuneSpec, out, resume: bool = False, stop_after_chunks: int | None = None,
               max_parallel: int | None = None, plots: bool = True, stream=None) -> bool:
    """Run (or continue) the search in ``out``; True when every batch is done and the outputs
    are written, False when stopped by ``stop_after_chunks`` (chunks trained in this call)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def say(text):
        print(f"[tune {spec.name}] {text}", file=stream or sys.stderr, flush=True)

    prepare_out(spec, out, resume)
    optuna = _optuna()
    store = storage(out)
    optuna.create_study(storage=store, study_name=STUDY_NAME, direction="minimize", load_if_exists=True)
    stop = stop_after_chunks
    for b in range(spec.n_batches):
        bdir = batch_dir(out, b)
        study = load_study(out, sampler_for(spec, b), store)
        record = read_batch(bdir)
        if record is None:
            fail_orphans(study, {e["number"] for r in batch_records(out) for e in r["trials"]}, say)
            record = ask_batch(spec, study, b)
            write_batch(spec, bdir, record)
        else:
            check_batch(study, record, bdir)
            for program in record["programs"]:  # a sweep file lost by hand is written again
                if not (bdir / program["sweep"]).is_file():
                    files.atomic_write_text(bdir / program["sweep"], program_toml(spec, record, program))
        numbers = [e["number"] for e in record["trials"]]
        if not _running(study, numbers):
            continue  # finished: nothing is retrained
        say(f"batch {b + 1}/{spec.n_batches}: trials {numbers[0]}-{numbers[-1]} x {spec.seeds} seeds "
            f"= {len(numbers) * spec.seeds} runs in {len(record['programs'])} program(s) -> {bdir}")
        for program in record["programs"]:
            finished, stop = train_program(bdir, program, stop, max_parallel)
            if not finished:
                say(f"stopped after the requested chunks; --resume continues batch {b + 1} from {bdir}")
                return False
        tell_batch(spec, study, bdir, record)
        rows = tune_outputs.write_tables(spec, out, study)
        done = [r for r in rows if r["batch"] == b]
        say(f"batch {b + 1} done: " + ", ".join(f"trial {r['number']} {tune_outputs.fmt(r['objective'])}"
                                               for r in done) + f"; best so far {tune_outputs.best_line(rows)}")
    study = load_study(out, None, store)
    rows = tune_outputs.write_tables(spec, out, study)
    notes = tune_outputs.write_plots(study, out, spec.objective) if plots else []
    for note in notes:
        say(note)
    say(f"done: {len(rows)} trials; best {tune_outputs.best_line(rows)}; rerun the best at {spec.best_seeds} "
        f"seeds: python -m aero_jax.sweep {out / 'best.toml'} --out {out / 'best'}")
    return True
