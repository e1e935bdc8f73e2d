"""The live logs of a study: progress.csv and TensorBoard events hold every run and iteration with
SB3's scalars, read back with TensorBoard's own reader; a study killed between a checkpoint and
its log rows resumes to logs equal to an uninterrupted run's (no repeated, no missing step)."""

from __future__ import annotations

import csv
import math
from types import SimpleNamespace

import numpy as np
import pytest

from aero_jax.sweep import live_log
from aero_jax.sweep.live_log import LiveLog

pytest.importorskip("tensorboardX")
event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def _metrics(n_runs=4, n_it=3, seed=0):
    """Hand-made metrics [R, I]: run r evaluates at its odd iterations only."""
    rng = np.random.default_rng(seed)
    f = lambda: rng.normal(size=(n_runs, n_it)).astype(np.float32)
    step = np.full((n_runs, n_it), -1, np.int32)
    step[:, 1::2] = 7
    dev = np.where(step >= 0, np.abs(f()) + 1, np.nan).astype(np.float32)
    return SimpleNamespace(
        eval_step=step,
        eval_deviation=dev,
        eval_voltage=np.abs(f()),
        policy_loss=f(),
        value_loss=np.abs(f()),
        entropy=f(),
        approx_kl=np.abs(f()),
        clip_fraction=np.abs(f()),
        rollout_reward=f(),
        rollout_voltage=np.abs(f()),
        episodes=np.ones((n_runs, n_it), np.int32),
    )


def _scalars(run_dir) -> dict:
    acc = event_accumulator.EventAccumulator(str(run_dir), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_rows_and_events_hold_sb3_scalars_of_every_run(tmp_path):
    m = _metrics()
    log = LiveLog(tmp_path, ["a", "b|x,y"], seeds=2, n_steps=2048)
    log.rebuild(m, [], [])
    log.append(m, range(4), 0, 2, chunk_s=2.0)
    log.append(m, range(4), 2, 3, chunk_s=0.5)
    log.close()
    with open(tmp_path / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 * 2 + 4  # every run, iterations 0-1 then 2
    r = next(r for r in rows if r["arm"] == "b|x,y" and r["seed"] == "1" and r["iteration"] == "1")
    assert int(r["env_steps"]) == 2 * 2048
    assert float(r["train/entropy_loss"]) == pytest.approx(-float(m.entropy[3, 1]))  # SB3's sign
    assert float(r["eval/mean_deviation_deg"]) == pytest.approx(float(m.eval_deviation[3, 1]))
    assert float(r["time/fps"]) == pytest.approx(2 * 2048 / 2.0)
    r0 = next(r for r in rows if r["arm"] == "a" and r["seed"] == "0" and r["iteration"] == "0")
    assert r0["eval/mean_deviation_deg"] == ""  # no evaluation at that iteration
    events = _scalars(tmp_path / "tb" / "b|x,y" / "seed_1")
    assert [s for s, _ in events["train/value_loss"]] == [2048, 4096, 6144]
    np.testing.assert_allclose([v for _, v in events["train/value_loss"]], m.value_loss[3], rtol=1e-6)
    assert events["eval/mean_deviation_deg"] == [(4096, pytest.approx(float(m.eval_deviation[3, 1])))]
    assert set(events) == set(live_log.SCALARS) | {"time/fps"} | set(live_log.SB3_DERIVED)
    # SB3's time/fps: steps since the start over seconds since the start (iteration 2: 6144 steps in 2.5 s).
    assert [v for _, v in events["time/fps"]] == [2048, 2048, int(6144 / 2.5)]


def test_a_rebuild_after_a_torn_append_equals_the_uninterrupted_logs(tmp_path):
    m = _metrics(n_runs=2, n_it=4, seed=1)
    whole, torn = tmp_path / "whole", tmp_path / "torn"
    for d in (whole, torn):
        d.mkdir()
    a = LiveLog(whole, ["a"], seeds=2, n_steps=64)
    a.rebuild(m, [], [])
    for lo in range(4):
        a.append(m, range(2), lo, lo + 1, chunk_s=1.0)
    a.close()
    b = LiveLog(torn, ["a"], seeds=2, n_steps=64)
    b.rebuild(m, [], [])
    for lo in range(3):
        b.append(m, range(2), lo, lo + 1, chunk_s=1.0)
    b.close()
    with open(torn / "progress.csv", "a") as fh:
        fh.write("a,0,3,256,1.5")  # a kill in the middle of the fourth chunk's rows
    c = LiveLog(torn, ["a"], seeds=2, n_steps=64)  # the resume: the checkpoint holds 4 iterations
    c.rebuild(m, [(range(2), 4)], [1.0] * 4)
    c.close()
    assert (torn / "progress.csv").read_text() == (whole / "progress.csv").read_text()
    for seed in (0, 1):
        assert _scalars(torn / "tb" / "a" / f"seed_{seed}") == _scalars(whole / "tb" / "a" / f"seed_{seed}")


def _without_fps(path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k != "time/fps"} for row in csv.DictReader(fh)]


@pytest.mark.slow
def test_a_study_killed_between_checkpoint_and_log_resumes_to_the_same_logs(tmp_path, tiny_sweep_run, monkeypatch):
    from aero_jax.sweep import cli

    real_append = LiveLog.append
    calls = []

    def killed_in_the_second(self, metrics, runs, lo, hi, chunk_s):
        calls.append(lo)
        if len(calls) == 2:  # the checkpoint of chunk 2 is committed, its rows half written
            with open(self.out / live_log.PROGRESS, "a") as fh:
                fh.write("a,0,1,4096,0.")
            raise KeyboardInterrupt
        real_append(self, metrics, runs, lo, hi, chunk_s)

    monkeypatch.setattr(LiveLog, "append", killed_in_the_second)
    out = tmp_path / "out"
    assert cli.main([str(tiny_sweep_run.toml), "--out", str(out)]) == 130
    monkeypatch.setattr(LiveLog, "append", real_append)
    assert cli.main([str(tiny_sweep_run.toml), "--out", str(out), "--resume"]) == 0
    assert _without_fps(out / "progress.csv") == _without_fps(tiny_sweep_run.out / "progress.csv")
    for arm in ("a", "b"):
        for seed in (0, 1):
            got = _scalars(out / "tb" / arm / f"seed_{seed}")
            want = _scalars(tiny_sweep_run.out / "tb" / arm / f"seed_{seed}")
            got.pop("time/fps"), want.pop("time/fps")
            assert got == want and len(want["train/policy_gradient_loss"]) == 2
    assert not math.isnan(float(_without_fps(out / "progress.csv")[0]["train/value_loss"]))


def test_peek_draws_the_evaluations_so_far_from_the_log(tmp_path, capsys):
    from aero_jax.analysis import peek

    m = _metrics(n_runs=4, n_it=4, seed=2)  # evaluations at iterations 1 and 3
    log = LiveLog(tmp_path, ["a", "b"], seeds=2, n_steps=100)
    log.rebuild(m, [], [])
    log.append(m, range(4), 0, 4, chunk_s=1.0)
    log.append(m, range(2), 4, 4, chunk_s=1.0)  # an empty chunk changes nothing
    log.close()
    assert peek.main([str(tmp_path)]) == 0
    table = (tmp_path / "live" / "table.md").read_text()
    d = m.eval_deviation[2:4, 3]  # arm b, both seeds, the latest evaluation (iteration 3: 400 steps)
    want = (
        f"| b | 400 | {d.mean():.2f} ± {d.std():.2f} | {np.median(d):.2f} | {m.eval_voltage[2:4, 3].mean():.2f} | "
        f"{int((d < 4).sum())}/2 |"
    )
    assert want in table
    assert (tmp_path / "live" / "curves.png").stat().st_size > 10_000
    assert peek.main([str(tmp_path / "nothing")]) == 2 and "progress.csv: missing" in capsys.readouterr().err
