"""A search's batches on disk: each batch's directory, its ``trials.json`` record and the
objective values of its finished programs, read by the search loop (:mod:`.search`) and its
tables (:mod:`.outputs`); and Optuna, imported quietly."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from aero_jax.store import files
from aero_jax.sweep import outputs as sweep_outputs
from aero_jax.tune import objective
from aero_jax.tune.spec import TuneSpec

DB_FILE = "optuna.db"
TRIALS_FILE = "trials.json"


def batch_dir(out: Path, b: int) -> Path:
    return Path(out) / f"batch_{b:03d}"


def _optuna():
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


def read_batch(bdir: Path) -> dict | None:
    path = Path(bdir) / TRIALS_FILE
    return files.read_json(path, "a batch's trial record") if path.is_file() else None


def batch_records(out: Path) -> list[dict]:
    """Every batch's ``trials.json``, in order."""
    records = []
    for bdir in sorted(Path(out).glob("batch_[0-9][0-9][0-9]")):
        record = read_batch(bdir)
        if record is not None:
            records.append(record)
    return records


def batch_values(spec: TuneSpec, bdir: Path, record: dict) -> dict[int, dict[str, np.ndarray]]:
    """``{trial number: {objective: [seeds]}}`` from the batch's finished programs."""
    values = {}
    for program in record["programs"]:
        out = bdir / program["name"]
        if not (out / sweep_outputs.MANIFEST).is_file():
            continue
        arms, vals = objective.run_values(out, spec.robust_plants)
        for e in record["trials"]:
            if e["program"] == program["name"]:
                i = arms.index(e["arm"])
                values[e["number"]] = {k: v[i] for k, v in vals.items()}
    return values


def trial_arm(spec: TuneSpec, params: dict, label: str, reference: str | None = None) -> dict:
    """A trial's arm table: the searched preset, the search's overrides with the trial's
    formulation and plant values, its traced PPO values."""
    env = {p.name: params[p.name] for p in spec.env_params_space}
    ppo = {p.name: params[p.name] for p in spec.ppo_traced_params}
    table = {"preset": spec.preset, "label": label, **({"reference": reference} if reference else {})}
    overrides = {**spec.overrides, **env}
    return {**table, **({"overrides": overrides} if overrides else {}), **({"ppo": ppo} if ppo else {})}
