"""The search loop: Optuna asks K trials, their K x S runs train as one sweep, Optuna is told.

A search's directory::

    search.json              the specification, the presets' contents and the numerics, the storage
    optuna.db                Optuna's study (SQLite) unless --storage names another storage
    batch_000/trials.json    the batch's trial numbers and parameters, written before training
    batch_000/batch_000.p0.toml   the batch as a sweep file: each trial one arm (one file per program)
    batch_000/p0/            that sweep's output (``python -m aero_jax.sweep``'s files and checkpoint)
    batch_000/p0/robust.npz  with robust_deviation: the final policies on the declared plants
    trials.csv, best.toml    every trial; the best configurations (a front's members) to rerun at more seeds
    pareto.csv, pareto.png   with several objectives: the Pareto front, deviation against voltage
    importances.json, *.png  Optuna's parameter importances per objective, its own plots

All but Optuna's plots are written again after each batch, so a running search shows its front.

Batch ``b`` asks with a sampler seeded from ``(sampler_seed, b)`` (:func:`sampler_for`): the
trials Optuna proposes depend only on the study's history, so a search that stopped and resumed
asks what an uninterrupted one asks. A batch with a ``trials.json`` is never asked again: a
finished one (its trials told) is skipped, a running one continues from its programs' checkpoints
and tells those same trial numbers. Trials of a batch that differ in a static field (``hidden``,
``n_steps``...) go to separate programs of that batch.

Several workers (``--worker``, on one machine or on hosts sharing ``--out``) run one search: each
claims the lowest batch that is neither told nor held (``batch_NNN/.lock``, a ``flock`` that the
kernel drops when its holder dies, so a killed worker's batch is claimed and continued by the
next), asking the batches in order under the directory's lock (``.lock``, held only while
claiming and telling), trains it as one program, tells it. With a sampler whose asks do not
depend on the running trials (``random``, or TPE before ``startup_trials``), the trials and
their numbers are those of one worker; only the order in which batches finish differs.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from aero_jax.config import ConfigError, hms
from aero_jax.store import files
from aero_jax.sweep import lifecycle, parallel
from aero_jax.sweep import spec as sweep_spec
from aero_jax.sweep.lock import LockedError, OutputLock, describe
from aero_jax.tune import objective, robust
from aero_jax.tune import outputs as tune_outputs
from aero_jax.tune.batches import (  # noqa: F401 (search's public names)
    DB_FILE,
    TRIALS_FILE,
    _optuna,
    batch_dir,
    batch_records,
    batch_values,
    read_batch,
    trial_arm,
)
from aero_jax.tune.spec import EXTENDABLE, TuneSpec, arm_name, differences

STUDY_NAME = "aero_jax.tune"
RECORD_FILE = "search.json"
LOCK_FILE = ".lock"
CLAIM_WAIT_S = 120.0
"""How long a worker waits for the directory's lock (another worker claiming or telling)."""
JOURNAL = "journal:"
"""``--storage journal:PATH``: Optuna's journal storage in a file (a shared filesystem)."""


def sampler_for(spec: TuneSpec, batch: int):
    """The sampler that asks batch ``batch``'s trials, seeded from ``(sampler_seed, batch)``."""
    optuna = _optuna()
    seed = int(np.random.SeedSequence([spec.sampler_seed, batch]).generate_state(1)[0])
    if spec.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if spec.sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed, population_size=max(spec.population, 2))
    # constant_liar: the trials asked together (still running) push the next ask elsewhere.
    return optuna.samplers.TPESampler(
        seed=seed, n_startup_trials=spec.startup_trials, multivariate=True, constant_liar=True
    )


# --------------------------------------------------------------------------------------
# The storage
# --------------------------------------------------------------------------------------


def _shown_storage(url: str | None) -> str | None:
    """``url`` as ``search.json`` records it and messages show it: its password hidden."""
    if url is None or url.startswith(JOURNAL):
        return url
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not a URL: refused by _open_storage
        return url


def _open_storage(url: str | None, out: Path):
    """The study's storage: ``out/optuna.db`` (SQLite) when ``url`` is None, Optuna's journal
    storage for ``journal:PATH``, else an RDB URL (``postgresql://user@host/db``, ``sqlite:///x.db``,
    ``mysql://...``). A storage that cannot be opened is a ConfigError naming ``--storage``."""
    optuna = _optuna()
    if url is None:
        return optuna.storages.RDBStorage(f"sqlite:///{(Path(out) / DB_FILE).resolve()}")
    if url.startswith(JOURNAL):
        path = Path(url[len(JOURNAL) :])
        if not url[len(JOURNAL) :] or path.is_dir() or not path.parent.is_dir():
            raise ConfigError(
                f"--storage {url}: give journal:PATH, a file in an existing directory (a shared "
                f"filesystem for workers on several hosts)"
            )
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        return JournalStorage(JournalFileBackend(str(path)))
    if url.startswith(("postgresql://", "postgres://")):
        # The driver the tune extra installs (psycopg 3): SQLAlchemy 2.0 defaults to psycopg2.
        url = "postgresql+psycopg://" + url.split("://", 1)[1]
    try:
        return optuna.storages.RDBStorage(url)
    except Exception as err:  # sqlalchemy's ArgumentError, OperationalError, a missing driver (ImportError)
        cause = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise ConfigError(
            f"--storage {_shown_storage(url)}: cannot open it ({cause}); give an RDB URL "
            f"(postgresql://USER@HOST:PORT/DB, sqlite:///FILE.db) or journal:FILE"
        ) from None


def load_study(out: Path, sampler=None, store=None, study_name: str | None = None):
    optuna = _optuna()
    return optuna.load_study(
        study_name=study_name or STUDY_NAME, storage=store or _open_storage(None, out), sampler=sampler
    )


# --------------------------------------------------------------------------------------
# The directory
# --------------------------------------------------------------------------------------


class _Search:
    """One process's view of a search: its spec, directory, storage and study name."""

    def __init__(self, spec: TuneSpec, out: Path, storage_url: str | None, say):
        self.spec, self.out, self.say = spec, Path(out), say
        self.storage_url = storage_url
        self.store = None
        self.study_name = STUDY_NAME

    def study(self, batch: int | None = None):
        sampler = None if batch is None else sampler_for(self.spec, batch)
        return load_study(self.out, sampler, self.store, self.study_name)


def _record(spec: TuneSpec, fingerprint: dict, storage: str | None, study_name: str) -> dict:
    return {
        "spec_file": spec.path,
        "spec": spec.record,
        "fingerprint": fingerprint,
        "optuna": _optuna().__version__,
        "storage": _shown_storage(storage),
        "study_name": study_name,
    }


def prepare_out(s: _Search, resume: bool, worker: bool = False, fingerprint: dict | None = None) -> str:
    """``"fresh"`` (``search.json`` written, the study created) or ``"resume"`` (the study
    opened); a ConfigError, with nothing written, when ``out`` holds something else, a search of
    other settings, presets or numerics, another storage, a study that disagrees with the batch
    directories, or (with ``resume``) nothing. A worker starts the search or joins it."""
    spec, out = s.spec, s.out
    optuna = _optuna()
    entries = [p for p in out.iterdir() if p.name != LOCK_FILE] if out.is_dir() else []
    record_path = out / RECORD_FILE
    fingerprint = fingerprint or {}
    if not entries:
        if resume and not worker:
            raise ConfigError(f"--out {out}: nothing to resume (no search there); drop --resume")
        external = s.storage_url is not None
        s.study_name = f"{STUDY_NAME}/{spec.name}/{uuid.uuid4().hex[:12]}" if external else STUDY_NAME
        s.store = _open_storage(s.storage_url, out) if external else None  # refused before anything is written
        directions = ["minimize"] * len(spec.objectives)
        files.atomic_write_json(record_path, _record(spec, fingerprint, s.storage_url, s.study_name))
        s.store = s.store or _open_storage(None, out)
        optuna.create_study(storage=s.store, study_name=s.study_name, directions=directions)
        return "fresh"
    if not record_path.is_file():
        raise ConfigError(f"--out {out}: holds files that are not a search's; give --out a new or empty directory")
    if not resume and not worker:
        raise ConfigError(f"--out {out}: holds a search; pass --resume to continue it, or --out DIR to start another")
    old = files.read_json(record_path, "the search's record")
    diff = differences(old.get("spec", {}), spec.record)
    if diff:
        raise ConfigError(
            f"--out {out}: the search there has other settings ({'; '.join(diff[:3])}); only "
            f"{', '.join(EXTENDABLE)} may change "
            f"on --resume: --out DIR for a new search"
        )
    if "fingerprint" in old:
        diff = differences(old["fingerprint"], fingerprint)
        if diff:
            raise ConfigError(
                f"--out {out}: the search there began under other presets or numerics "
                f"({'; '.join(diff[:3])}): AERO_JAX_CONFIGS, JAX_DEFAULT_PRNG_IMPL, XLA_FLAGS or the "
                f"jax version changed; restore them, or --out DIR for a new search"
            )
    else:
        say_note = "the search began before its presets and numerics were recorded: they are not checked"
        s.say(f"note: {say_note}")
    recorded_storage = old.get("storage")
    if s.storage_url is None and recorded_storage is not None:
        if recorded_storage != _shown_storage(recorded_storage) or "***" in recorded_storage:
            raise ConfigError(
                f"--out {out}: the search's study is in {recorded_storage}: give --storage again (with its password)"
            )
        s.storage_url = recorded_storage
    if _shown_storage(s.storage_url) != recorded_storage:
        raise ConfigError(
            f"--out {out}: the search's study is in {recorded_storage or 'its ' + DB_FILE}, not in "
            f"{_shown_storage(s.storage_url) or DB_FILE}: give --storage as it began"
        )
    if s.storage_url is None and not (out / DB_FILE).is_file():
        raise ConfigError(
            f"--out {out}: {DB_FILE} is missing (deleted?): the batch directories record trials of a "
            f"study that is gone; start the search again in a new --out"
        )
    s.study_name = old.get("study_name", STUDY_NAME)
    s.store = _open_storage(s.storage_url, out)
    try:
        study = s.study()
    except KeyError:
        raise ConfigError(
            f"--out {out}: the storage {recorded_storage or DB_FILE} holds no study "
            f"{s.study_name!r}; start the search again in a new --out"
        ) from None
    records = batch_records(out)
    if len(records) > spec.n_batches:
        raise ConfigError(
            f"{spec.path}: [search] asks for {spec.n_trials} trials, but {out} holds "
            f"{len(records) * spec.trials_per_batch} already ({len(records)} batches): give at least that many"
        )
    _check_agreement(study, records, out)
    if old.get("optuna") != optuna.__version__:
        s.say(
            f"note: the search began with Optuna {old.get('optuna')}, this is {optuna.__version__}: its next "
            f"samples may differ from an uninterrupted search's"
        )
    if old.get("spec") != spec.record:
        files.atomic_write_json(record_path, {**old, "spec": spec.record})
    return "resume"


def _check_agreement(study, records: list[dict], out: Path) -> None:
    """The study and the batch directories tell one story: every trial a ``trials.json``
    records is in the study with those parameters, and every trial of the study is recorded in a
    batch directory, but those failed and those of an ask that an interruption cut short (running,
    asked for the batch after the last recorded one). A deleted batch directory is refused (its
    trials would be told twice, their history used by the sampler and the plots)."""
    by_number = {t.number: t for t in study.get_trials(deepcopy=False)}
    for record in records:
        _check_batch(study, record, batch_dir(out, record["batch"]), by_number)
    recorded = {e["number"] for r in records for e in r["trials"]}
    next_batch = max((r["batch"] for r in records), default=-1) + 1
    running = _optuna().trial.TrialState.RUNNING
    stray = [
        t
        for t in by_number.values()
        if t.number not in recorded
        and t.state.name != "FAIL"
        and not (t.state == running and t.user_attrs.get("batch", next_batch) >= next_batch)
    ]
    if stray:
        batches = sorted({t.user_attrs.get("batch", -1) for t in stray})
        where = ", ".join(batch_dir(out, b).name for b in batches if b >= 0) or "unknown batches"
        raise ConfigError(
            f"--out {out}: the study holds trial(s) {', '.join(str(t.number) for t in stray[:6])} "
            f"that no batch directory records ({where} deleted?): the study and the batch directories "
            f"disagree; start the search again in a new --out"
        )


def _check_batch(study, record: dict, bdir: Path, by_number: dict | None = None) -> None:
    """The study holds the trials ``trials.json`` records, with those parameters."""
    by_number = by_number or {t.number: t for t in study.get_trials(deepcopy=False)}
    for e in record["trials"]:
        t = by_number.get(e["number"])
        if t is None or t.params != e["optuna_params"]:
            what = "lacks" if t is None else "holds other parameters for"
            raise ConfigError(
                f"{bdir / TRIALS_FILE}: the study in {DB_FILE} {what} trial {e['number']}; was "
                f"{DB_FILE} replaced? Start the search again in a new --out"
            )


# --------------------------------------------------------------------------------------
# One batch
# --------------------------------------------------------------------------------------


def _jsonable(v):
    return list(v) if isinstance(v, tuple) else v


def ask_batch(spec: TuneSpec, study, b: int) -> dict:
    """Ask ``trials_per_batch`` trials (each marked with its batch); the batch's record."""
    dists = spec.distributions()
    static = [p.name for p in spec.static_params]
    entries, groups = [], {}
    for _ in range(spec.trials_per_batch):
        t = study.ask(dists)
        t.set_user_attr("batch", b)
        params = {p.name: _jsonable(p.decode(t.params[p.name])) for p in spec.space}
        entry = {"number": t.number, "arm": arm_name(spec, t.number), "params": params, "optuna_params": dict(t.params)}
        entries.append(entry)
        groups.setdefault(json.dumps({k: params[k] for k in static}, sort_keys=True), []).append(entry)
    programs = []
    for j, (key, members) in enumerate(groups.items()):
        name = f"p{j}"
        for e in members:
            e["program"] = name
        programs.append(
            {
                "name": name,
                "sweep": f"batch_{b:03d}.{name}.toml",
                "static": json.loads(key),
                "arms": [e["arm"] for e in members],
            }
        )
    return {"batch": b, "sampler": spec.sampler, "trials": entries, "programs": programs}


def program_sweep(spec: TuneSpec, record: dict, program: dict, bdir: Path) -> sweep_spec.SweepSpec:
    """The sweep of one program of a batch (checked as a sweep file is): each trial an arm."""
    b = record["batch"]
    members = [e for e in record["trials"] if e["program"] == program["name"]]
    numbers = [e["number"] for e in members]
    raw = {
        "sweep": {
            "description": f"search {spec.name}, batch {b}, trials {numbers[0]}-{numbers[-1]}",
            "seeds": spec.seeds,
            "total_timesteps": spec.total_timesteps,
            "eval_freq": spec.eval_freq,
            "chunk_iterations": spec.chunk_iterations,
            "seed_offset": spec.seed_offset,
        },
        "ppo": {**spec.ppo, **program["static"]},
        "arms": {e["arm"]: trial_arm(spec, e["params"], f"trial {e['number']}") for e in members},
    }
    return sweep_spec.from_table(raw, str(bdir / program["sweep"]), program["sweep"][:-5])


def _program_comment(spec: TuneSpec, record: dict, program: dict) -> str:
    return (
        f"Batch {record['batch']} of the search {spec.name} ({spec.path}), program {program['name']}, written "
        f"by\npython -m aero_jax.tune: each arm is one trial of the search's Optuna study."
    )


def _write_program_file(spec: TuneSpec, bdir: Path, record: dict, program: dict) -> None:
    sweep = program_sweep(spec, record, program, bdir)
    files.atomic_write_text(bdir / program["sweep"], sweep.to_toml(_program_comment(spec, record, program)))


def write_batch(spec: TuneSpec, bdir: Path, record: dict) -> None:
    """The programs' sweep files, then ``trials.json`` (which marks the batch as asked)."""
    for program in record["programs"]:
        _write_program_file(spec, bdir, record, program)
    files.atomic_write_json(bdir / TRIALS_FILE, record)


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


def _train_program(spec: TuneSpec, bdir: Path, record: dict, program: dict, stop: int | None, max_parallel: int | None):
    """Train (or continue, or skip when finished) one program, then its robust evaluation;
    ``(finished, chunks left of stop)``."""
    out = bdir / program["name"]
    if not lifecycle.is_finished(out):
        resolved = program_sweep(spec, record, program, bdir).resolve()
        if parallel.is_main_process():
            lifecycle.clear_stale(out)
        before = lifecycle.checkpointed_chunks(out)
        resume = lifecycle.has_checkpoint(out)
        # Process 0 holds the program's directory while it trains (as the sweep's command does); the
        # others find its lock file there, which tells them that they see the same directory.
        with OutputLock(out) if parallel.is_main_process() else contextlib.nullcontext():
            parallel.barrier(f"aero_jax.tune {bdir.name}/{program['name']}")
            result = lifecycle.train(resolved, out, resume=resume, max_parallel=max_parallel, stop_after_chunks=stop)
        if result is None:
            return False, 0
        stop = None if stop is None else stop - (len(result.chunk_s) - before)
    if spec.robust_plants and parallel.is_main_process() and robust.read(out, spec.robust_plants) is None:
        robust.evaluate(out, spec.robust_plants)
    return True, stop


def tell_batch(spec: TuneSpec, study, bdir: Path, record: dict) -> None:
    """Tell Optuna each trial's objectives (each the mean over its seeds); a non-finite one
    fails the trial."""
    values = batch_values(spec, bdir, record)
    for n in _running(study, [e["number"] for e in record["trials"]]):
        told = [objective.trial_value(values[n][name]) for name in spec.objectives]
        if all(np.isfinite(told)):
            study.tell(n, told if spec.multi else told[0])
        else:
            study.tell(n, state=_optuna().trial.TrialState.FAIL)


# --------------------------------------------------------------------------------------
# Claims: which process trains which batch
# --------------------------------------------------------------------------------------


@contextlib.contextmanager
def _directory_lock(out: Path, wait_s: float):
    """The search directory's lock, waited for up to ``wait_s`` (another worker claiming)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            lock = OutputLock(out).acquire()
            break
        except LockedError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.2)
    try:
        yield lock
    finally:
        lock.release()


def claim(s: _Search):
    """``(b, record, batch lock)`` of the lowest batch neither told nor held by another worker,
    asked first when it has no record; None when every batch is told or held. The caller holds
    the directory's lock, so no other worker asks or tells meanwhile."""
    spec, out = s.spec, s.out
    records = {r["batch"]: r for r in batch_records(out)}
    study0 = s.study()
    _check_agreement(study0, list(records.values()), out)
    for b in range(spec.n_batches):
        bdir = batch_dir(out, b)
        record = records.get(b)
        if record is not None and not _running(study0, [e["number"] for e in record["trials"]]):
            continue  # told: nothing is retrained
        lock = OutputLock(bdir)
        try:
            lock.acquire()
        except LockedError:
            continue  # another worker trains it
        try:
            study = s.study(b)
            if record is None:
                fail_orphans(study, {e["number"] for r in records.values() for e in r["trials"]}, s.say)
                record = ask_batch(spec, study, b)
                write_batch(spec, bdir, record)
            else:
                if lock.took_over_from:
                    s.say(f"batch {b + 1}: taking over from {describe(lock.took_over_from)} (stopped)")
                for program in record["programs"]:  # a sweep file lost by hand is written again
                    if not (bdir / program["sweep"]).is_file():
                        _write_program_file(spec, bdir, record, program)
        except BaseException:
            lock.release()
            raise
        return b, record, lock
    return None


def _held_batches(s: _Search) -> list[int]:
    """Batches recorded, not told: trained by other workers now (or by none, if killed)."""
    study = s.study()
    return [r["batch"] for r in batch_records(s.out) if _running(study, [e["number"] for e in r["trials"]])]


# --------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------


_FAILED = -2  # the batch number process 0 sends when it stopped


def _broadcast(value: int) -> int:
    """Process 0's ``value`` on every process (several processes train one batch together)."""
    if parallel.process_count() == 1:
        return value
    return parallel.gather_codes(value if parallel.is_main_process() else 0)[0]


def search_eta(spec: TuneSpec, rows: list[dict], batch_s: list[float]) -> str:
    """``"N of M batches told; K left, about T at this process's mean batch time"``: the
    search's progress line after a batch (with several workers, the batches left are shared)."""
    told = len({r["batch"] for r in rows if r["state"] != "RUNNING"})
    left = spec.n_batches - told
    if left <= 0 or not batch_s:
        return f"{told} of {spec.n_batches} batches told"
    mean = sum(batch_s) / len(batch_s)
    return (
        f"{told} of {spec.n_batches} batches told; {left} left, about {hms(left * mean)} at this "
        f"process's {hms(mean)} per batch (ETA {time.strftime('%H:%M', time.localtime(time.time() + left * mean))})"
    )


def run_search(
    spec: TuneSpec,
    out,
    resume: bool = False,
    stop_after_chunks: int | None = None,
    max_parallel: int | None = None,
    plots: bool = True,
    stream=None,
    storage: str | None = None,
    worker: bool = False,
    fingerprint: dict | None = None,
) -> bool:
    """Run (or continue, or as a ``worker`` join) the search in ``out``; True when this process
    has nothing left to train (every batch told, the outputs written; or the rest held by other
    workers), False when stopped by ``stop_after_chunks`` (chunks trained in this call).

    With several processes (one JAX program over hosts) process 0 claims, asks, tells and writes;
    every process trains the claimed batch's programs, which it reads from the shared ``out``."""
    out = Path(out)
    main = parallel.is_main_process()

    def say(text):
        if main:
            print(f"[tune {spec.name}] {text}", file=stream or sys.stderr, flush=True)

    s = _Search(spec, out, storage, say)
    fingerprint = fingerprint if fingerprint is not None else spec.fingerprint()
    first = True
    stop = stop_after_chunks
    batch_s: list[float] = []  # wall time of each batch this process trained to the end, for the ETA
    while True:
        claimed = None
        try:
            if main:
                with _directory_lock(out, CLAIM_WAIT_S) if worker else contextlib.nullcontext():
                    if first:
                        prepare_out(s, resume, worker, fingerprint)
                    claimed = claim(s)
        except BaseException:
            _broadcast(_FAILED)  # the other processes stop too (they wait for the batch number)
            raise
        first = False
        b = _broadcast(-1 if claimed is None else claimed[0])
        if b == _FAILED:
            raise ConfigError(f"process 0 of {parallel.process_count()} stopped before this batch (see its message)")
        if b < 0:
            break
        bdir = batch_dir(out, b)
        record = claimed[1] if main else read_batch(bdir)
        t0 = time.monotonic()
        try:
            numbers = [e["number"] for e in record["trials"]]
            say(
                f"batch {b + 1}/{spec.n_batches}: trials {numbers[0]}-{numbers[-1]} x {spec.seeds} seeds "
                f"= {len(numbers) * spec.seeds} runs in {len(record['programs'])} program(s) -> {bdir}"
            )
            for program in record["programs"]:
                finished, stop = _train_program(spec, bdir, record, program, stop, max_parallel)
                if not finished:
                    say(f"stopped after the requested chunks; --resume continues batch {b + 1} from {bdir}")
                    return False
            if main:
                with _directory_lock(out, CLAIM_WAIT_S) if worker else contextlib.nullcontext():
                    study = s.study()
                    tell_batch(spec, study, bdir, record)
                    rows = tune_outputs.write_tables(spec, out, study)
                    # The front so far, as a picture, while the search goes on (Optuna's plots: at the end).
                    tune_outputs.write_figures(spec, study, out, rows, plots=False)
                done = [r for r in rows if r["batch"] == b]
                batch_s.append(time.monotonic() - t0)
                say(
                    f"batch {b + 1} done: "
                    + ", ".join(f"trial {r['number']} {tune_outputs.fmt_values(spec, r)}" for r in done)
                    + f"; {tune_outputs.best_line(spec, rows)}"
                )
                say(search_eta(spec, rows, batch_s))
        finally:
            if main:
                claimed[2].release()
    if not main:
        return True
    with _directory_lock(out, CLAIM_WAIT_S) if worker else contextlib.nullcontext():
        others = _held_batches(s)
        if others:
            say(
                f"this worker is done; batch(es) {', '.join(str(b + 1) for b in others)} are held by other "
                f"workers (the last to finish writes the outputs)"
            )
            return True
        study = s.study()
        rows = tune_outputs.write_tables(spec, out, study)
        notes = tune_outputs.write_figures(spec, study, out, rows, plots)
    for note in notes:
        say(note)
    rerun = f"python -m aero_jax.sweep {out / 'best.toml'} --out {out / 'best'}"
    say(
        f"done: {len(rows)} trials; {tune_outputs.best_line(spec, rows)}; rerun "
        f"{'the front' if spec.multi else 'the best'} at {spec.best_seeds} seeds: {rerun}"
    )
    return True
