"""Issue 16 part 3: the command line's bad inputs and its fault rehearsal on the twin.

Every bad input is one line on stderr naming the argument (or file), exit code 2, and
nothing written: the output directory is not created. ``--fault NAME[@READ]`` injects each
fault into the twin; the run then stops safely with exit code 1.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from aero_jax.hardware import cli
from aero_jax.hardware import train as train_mod
from aero_jax.hardware.cli import main
from aero_jax.hardware.logs import read_events
from aero_jax.learner import policy_files, ppo
from aero_jax.store import checkpointer, files
from aero_jax.task.evaluation import EvalMetrics

SIM = ["--backend", "sim", "--no-realtime", "--log-level", "ERROR"]
TINY = ["--n-steps", "64", "--batch-size", "16", "--n-epochs", "2"]


def _usage_error(capsys, argv, *words):
    """Run ``argv``; check rc 2 and one stderr line holding ``words``."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture()
def hardware_run(tmp_path):
    """A hardware run's folder (run.json and one checkpoint), written without training."""
    run = tmp_path / "hwrun"
    config = ppo.PPOConfig.from_defaults(where="test", n_steps=64, batch_size=16, n_epochs=2)
    files.atomic_write_json(
        run / "run.json",
        {
            "spec": {"preset": "baseline", "overrides": {}},
            "config": train_mod.config_to_json(config),
            "seed": 0,
            "label": "test",
        },
    )
    tree = train_mod._template(config)
    tree["params"]["log_std"] = np.full_like(tree["params"]["log_std"], -0.5)
    checkpointer.Checkpointer(run / "checkpoints").save(64, tree, {"iteration": 1, "history": []})
    return run


@pytest.mark.parametrize("steps", ["0", "-1"])
def test_nonpositive_steps(capsys, tmp_path, steps):
    out = tmp_path / "out"
    _usage_error(capsys, ["train", *SIM, "--steps", steps, "--out", str(out)], "--steps", steps)
    assert not out.exists()


def test_out_is_an_existing_file(capsys, tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    _usage_error(capsys, ["train", *SIM, "--steps", "64", "--out", str(f)], "--out", "not a directory")
    assert f.read_text() == "x"


def _eval_refused(capsys, tmp_path, policy, flags, *words):
    """``eval --policy POLICY FLAGS`` is refused (:func:`_usage_error`) and writes no ``--out``."""
    out = tmp_path / "ev"
    _usage_error(capsys, ["eval", *SIM, "--policy", str(policy), *flags, "--out", str(out)], *words)
    assert not out.exists()


def test_corrupt_run_json(capsys, tmp_path, hardware_run):
    (hardware_run / "run.json").write_text("{not json")
    _eval_refused(capsys, tmp_path, hardware_run, [], "run.json")


def test_corrupt_policies_json(capsys, tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / policy_files.POLICIES_INDEX).write_text('{"arms": ')
    _eval_refused(capsys, tmp_path, sweep, [], "policies.json")


def test_unknown_arm_and_seed(capsys, tmp_path, random_policy_sweep):
    _eval_refused(capsys, tmp_path, random_policy_sweep, ["--arm", "nope"], "'nope'", "baseline")
    _eval_refused(capsys, tmp_path, random_policy_sweep, ["--arm", "baseline", "--seed", "5"], "seed", "0..1")


def test_arm_with_a_hardware_run(capsys, tmp_path, hardware_run):
    _eval_refused(capsys, tmp_path, hardware_run, ["--arm", "baseline"], "--arm", "hardware run")


def test_quanser_without_the_sdk(capsys, tmp_path, monkeypatch, hardware_run):
    monkeypatch.setitem(sys.modules, "quanser", None)  # "import quanser" fails
    monkeypatch.delitem(sys.modules, "quanser.hardware", raising=False)
    out = tmp_path / "ev"
    _usage_error(
        capsys,
        ["eval", "--backend", "quanser", "--policy", str(hardware_run), "--out", str(out)],
        "--backend quanser",
        "Quanser SDK",
    )
    assert not out.exists()
    out = tmp_path / "tr"
    _usage_error(capsys, ["train", "--backend", "quanser", "--steps", "64", "--out", str(out)], "Quanser SDK")
    assert not out.exists()


def test_bad_fault_names(capsys, tmp_path):
    out = tmp_path / "out"
    _usage_error(
        capsys,
        ["train", *SIM, "--steps", "64", "--out", str(out), "--fault", "melt"],
        "--fault",
        "'melt'",
        "slip",
        "hang",
        "logfail",
    )
    _usage_error(capsys, ["train", *SIM, "--steps", "64", "--out", str(out), "--fault", "slip@x"], "READ")
    _usage_error(
        capsys,
        ["train", "--backend", "quanser", "--steps", "64", "--out", str(out), "--fault", "slip"],
        "sim backend only",
    )
    assert not out.exists()


def test_existing_checkpoint_without_resume_writes_nothing(capsys, hardware_run):
    before = sorted(p.name for p in hardware_run.iterdir())
    _usage_error(capsys, ["train", *SIM, "--steps", "64", "--out", str(hardware_run)], "--resume")
    assert sorted(p.name for p in hardware_run.iterdir()) == before


@pytest.mark.parametrize(
    "fault, error",
    [
        ("slip@25", "ImplausibleReading"),
        ("amp@25", "AmplifierFault"),
        ("drop@25", "SensorReadError"),
        ("logfail@25", "OSError"),
    ],
)
def test_fault_rehearsal_on_the_twin(capsys, tmp_path, random_policy_sweep, fault, error):
    """``eval --fault`` on the twin: the run stops safely in the settling phase (exit 1, one
    line), and the event log (where it could be written) says why."""
    out = tmp_path / "ev"
    rc = main(
        ["eval", *SIM, "--policy", str(random_policy_sweep), "--arm", "baseline", "--out", str(out), "--fault", fault]
    )
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and error in err and "stopped safely" in err
    events = read_events(out / "events.jsonl")
    if fault.startswith("logfail"):
        return  # the disk is "full": the stop ran, its log lines could not be written
    stop = [e for e in events if e["event"] == "safe_stop"]
    assert len(stop) == 1 and error in stop[0]["reason"]
    assert [e["step"] for e in events if e["event"] == "shutdown"] == [
        "0 V written",
        "amplifier disabled",
        "device closed",
    ]


def _flip_a_byte(step_dir: Path) -> Path:
    files = [
        p for p in step_dir.rglob("*") if p.is_file() and p.name not in ("checksums.json",) and "metadata" not in p.name
    ]
    target = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    return target


def test_damaged_checkpoint_is_refused(capsys, tmp_path, hardware_run):
    """A flipped byte in a data file: the checkpointer's checksums refuse it (a ValueError
    subclass), the CLI says so in one line with exit 2."""
    latest = checkpointer.Checkpointer(hardware_run / "checkpoints").latest()
    _flip_a_byte(hardware_run / "checkpoints" / latest["path"])
    out = tmp_path / "ev"
    _usage_error(capsys, ["eval", *SIM, "--policy", str(hardware_run), "--out", str(out)], "--policy")
    assert not out.exists()


@pytest.mark.slow
def test_train_with_a_plant_file_records_it_and_uses_it(tmp_path):
    """``--plant`` (an identified unit) reaches run.json's formulation and the twin's plant."""
    plant = tmp_path / "unit.toml"
    plant.write_text("[plant]\nthrust_scale = 0.8\n\n[identification]\nfield = 'ignored'\n")
    out = tmp_path / "run"
    rc = main(
        [
            "train",
            "--backend",
            "sim",
            "--no-realtime",
            "--steps",
            "1024",
            "--n-steps",
            "1024",
            "--eval-freq",
            "1024",
            "--out",
            str(out),
            "--plant",
            str(plant),
        ]
    )
    assert rc == 0
    run = json.loads((out / "run.json").read_text())
    assert run["spec"]["overrides"] == {"thrust_scale": 0.8}


# --------------------------------------------------------------------------------------
# Issue 23: one log format across the commands; eval's outputs under ./results
# --------------------------------------------------------------------------------------


def test_check_and_eval_log_their_shutdown_in_one_format(caplog, tmp_path, random_policy_sweep):
    caplog.set_level(logging.DEBUG, logger="aero_jax.hardware")
    assert main(["check", *SIM]) == 0
    check = [r for r in caplog.records if r.name == "aero_jax.hardware"]
    caplog.clear()
    assert (
        main(["eval", *SIM, "--policy", str(random_policy_sweep), "--arm", "baseline", "--out", str(tmp_path / "ev")])
        == 0
    )
    ev = [r for r in caplog.records if r.name == "aero_jax.hardware"]

    def shutdown(records):
        return [r.getMessage() for r in records if r.getMessage().split(" ")[0] in ("safe_stop", "shutdown")]

    assert (
        shutdown(check)
        == shutdown(ev)
        == [
            'safe_stop reason="normal end"',
            'shutdown step="0 V written"',
            'shutdown step="amplifier disabled"',
            'shutdown step="device closed"',
        ]
    )
    assert not [r.getMessage() for r in check if "{" in r.getMessage()]  # no dicts: key=value, as eval has it
    assert not [r.getMessage() for r in check if r.levelno >= logging.WARNING]  # check's own 0 V is no warning
    assert logging.getLogger("jax").level >= logging.WARNING  # at --log-level INFO: no "Unable to initialize backend"


def test_eval_writes_under_results_by_default(tmp_path, monkeypatch, random_policy_sweep):
    monkeypatch.chdir(tmp_path)
    assert main(["eval", *SIM, "--policy", str(random_policy_sweep), "--arm", "baseline", "--seed", "1"]) == 0
    out = tmp_path / "results" / "hardware_eval" / "sweep_baseline_seed1_sim"
    assert json.loads((out / "eval_metrics.json").read_text())["deviation_deg"] > 0
    assert [p.name for p in tmp_path.iterdir()] == ["results"]  # no ./hardware_eval
    # one evaluation a folder: the next default is a new one
    assert cli.default_eval_out("sweep_baseline_seed1", "sim") == Path(
        "results/hardware_eval/sweep_baseline_seed1_sim_2"
    )


def test_eval_options_skip_the_plot_and_take_the_callers_model_run(tmp_path, random_policy_sweep):
    """The in-process seam (twin_units' lean eval): ``eval_options`` leaves out the PNG and scores
    the JAX model with the caller's function, whose numbers ``eval_metrics.json`` records."""
    calls = []

    def model_run(params, env_params):
        calls.append(sorted(params))
        return EvalMetrics(deviation_deg=np.float32(1.25), voltage=np.float32(0.5), crashed=np.bool_(False))

    out = tmp_path / "lean"
    argv = ["eval", *SIM, "--policy", str(random_policy_sweep), "--arm", "baseline", "--out", str(out)]
    assert main(argv, eval_options=cli.EvalOptions(plot=False, evaluate_model=model_run)) == 0
    metrics = json.loads((out / "eval_metrics.json").read_text())
    assert metrics["model"] == {"deviation_deg": 1.25, "voltage": 0.5} and len(calls) == 1
    assert (out / "eval_trace.npz").exists() and not (out / "eval_trace.png").exists()


def test_default_eval_out_gives_distinct_arms_distinct_directories(tmp_path):
    """One filename rule (aero_jax.store.file_names): arms that differ only in a character a file
    name cannot carry get distinct directories (the earlier own rule wrote all three ``a_b``)."""
    outs = [cli.default_eval_out(f"sweep_{arm}_seed0", "sim", root=tmp_path) for arm in ("a/b", "a|b", "a_b")]
    assert [o.name for o in outs] == ["sweep_a%2Fb_seed0_sim", "sweep_a|b_seed0_sim", "sweep_a_b_seed0_sim"]
    assert all(o.parent == tmp_path for o in outs)  # no separator became a subdirectory
    # the names of letters, digits and +-._ map as before
    for name in ("sweep_baseline_seed1", "run-3", "new_setting+action_penalty_seed2", "v1.2"):
        assert cli.default_eval_out(name, "quanser", root=tmp_path).name == f"{name}_quanser"
    # a taken directory still gets _2, _3, ...
    outs[0].mkdir()
    assert cli.default_eval_out("sweep_a/b_seed0", "sim", root=tmp_path).name == "sweep_a%2Fb_seed0_sim_2"


def test_options_take_their_type_and_default_from_the_dataclass_field():
    """One builder (options.add_field_arguments) for the device's safety options and identify's fit
    options: each option's type is its field's annotation, its default the field's value."""
    import argparse
    import dataclasses

    from aero_jax.hardware import options
    from aero_jax.hardware.safety import SafetyConfig
    from aero_jax.identify.cli import build_parser as identify_parser
    from aero_jax.identify.fit import FitOptions

    args = cli.build_parser().parse_args(["eval", "--backend", "sim", "--policy", "p"])
    s = SafetyConfig()
    assert (args.max_overruns, args.watchdog_s, args.stop_cap, args.model_check_factor, args.max_quick_stops) == (
        s.max_overruns,
        s.watchdog_timeout,
        s.stop_cap,
        s.model_check_factor,
        s.max_quick_stops,
    )
    fit = identify_parser().parse_args(["d", "--out", "p.toml", "--holdout-every", "3"])
    assert (fit.window_s, fit.holdout_every, fit.rel_std_limit) == (
        FitOptions().window_s,
        3,
        FitOptions().rel_std_limit,
    )

    @dataclasses.dataclass(frozen=True)
    class Toy:
        count: int = 3
        gain: float = 0.5

    p = argparse.ArgumentParser()
    options.add_field_arguments(p, Toy(), {"count": "how many", "gain": "how much"}, {"gain": "--k"})
    assert vars(p.parse_args([])) == {"count": 3, "k": 0.5}
    parsed = p.parse_args(["--count", "7", "--k", "2"])
    assert parsed.count == 7 and type(parsed.count) is int and parsed.k == 2.0 and type(parsed.k) is float
    with pytest.raises(SystemExit):
        p.parse_args(["--count", "1.5"])  # an int field takes no fraction


# ---- bad numbers and malformed options: one line, exit 2, nothing driven or written ----------
# (each passed, crashed or printed argparse's 25 lines of usage before)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["eval", "--mismatch", "Jp=0"], "finite number > 0"),
        (["eval", "--mismatch", "Jp=NaN"], "finite number > 0"),
        (["eval", "--mismatch", "Jp=-1"], "finite number > 0"),
        (["eval", "--mismatch", "Jp=abc"], "--mismatch Jp"),
        (["eval", "--mismatch", "Jp"], "KEY=VALUE"),
        (["eval", "--mismatch", "Jq=2"], "unknown plant field"),
        (["check", "--watchdog-s", "-1"], "--watchdog-s"),
        (["check", "--watchdog-s", "nan"], "--watchdog-s"),
        (["check", "--latency-s", "-1"], "--latency-s"),
        (["check", "--sensor-noise-deg", "nan"], "--sensor-noise-deg"),
        (["check", "--volts", "nan"], "--volts"),
        (["check", "--volts", "0"], "at least"),
        (["check", "--seconds", "-1"], "--seconds"),
        (["check", "--seconds", "0.1"], "--seconds"),
        (["check", "--seconds", "nan"], "--seconds"),
        (["train", "--steps", "nan"], "--steps"),
        (["train", "--steps", "1000000000000"], "--steps"),
    ],
)
def test_bad_numbers_are_one_line_before_anything_runs(argv, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    reference = Path(__file__).resolve().parent.parent / "results" / "reference" / "ablations"
    extra = {"eval": ["--policy", str(reference)], "train": ["--out", str(tmp_path / "run")], "check": []}[argv[0]]
    try:
        code = cli.main([argv[0], "--backend", "sim", *extra, *argv[1:]])
    except SystemExit as exited:  # argparse's own refusals
        code = exited.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not any(tmp_path.iterdir())  # no run directory, no ./results/hardware_eval


def test_a_hung_device_whose_stop_cannot_complete_says_so_and_exits_4(tmp_path, capsys, monkeypatch):
    """A hung backend (every call times out): the stop's 0 V, disable and close fail; the command
    said "stopped safely after a fault" (exit 1). Only the HIL watchdog can cut the drive now."""
    monkeypatch.chdir(tmp_path)
    reference = Path(__file__).resolve().parent.parent / "results" / "reference" / "ablations"
    code = cli.main(
        [
            "eval",
            "--backend",
            "sim",
            "--no-realtime",
            "--policy",
            str(reference),
            "--arm",
            "new_setting",
            "--seed",
            "0",
            "--fault",
            "hang",
            "--call-timeout-s",
            "0.5",
            "--out",
            str(tmp_path / "ev"),
        ]
    )
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert code == cli.EXIT_STOP_FAILED and len(err) == 1
    assert "could not complete" in err[0] and "0 V written" in err[0] and "watchdog" in err[0]
    assert "stopped safely" not in " ".join(err)


def _resume_argv(out, steps: int) -> list[str]:
    """``train --resume`` of the run in ``out`` to ``steps``, the run's own PPO settings."""
    return [
        "train",
        "--backend",
        "sim",
        "--no-realtime",
        "--steps",
        str(steps),
        "--eval-freq",
        "100000",
        "--out",
        str(out),
        "--resume",
    ]


def test_resume_with_other_ppo_settings_or_seed_is_refused(tmp_path, capsys, tiny_train):
    out = tmp_path / "run"
    assert tiny_train(out) == 0
    capsys.readouterr()
    for flags in (["--n-steps", "128", "--batch-size", "32", "--n-epochs", "1"], ["--train-seed", "3"]):
        assert main([*_resume_argv(out, 128), *flags]) == 2
        err = capsys.readouterr().err
        assert "--resume" in err and "trained with" in err and len(err.strip().splitlines()) == 1


def test_a_checkpoint_copied_from_another_run_is_refused(tmp_path, capsys, tiny_train):
    import shutil

    a, b = tmp_path / "a", tmp_path / "b"
    assert tiny_train(a) == 0 and tiny_train(b, "--train-seed", "1") == 0
    shutil.rmtree(b / "checkpoints")
    shutil.copytree(a / "checkpoints", b / "checkpoints")
    capsys.readouterr()
    code = main(_resume_argv(b, 128))
    err = capsys.readouterr().err
    assert code in (1, 2) and "another run" in err and "Traceback" not in err


def test_fallback_resumes_a_run_whose_newest_checkpoint_is_damaged(
    tmp_path, capsys, tiny_train, damage_newest_checkpoint
):
    out = tmp_path / "run"
    assert tiny_train(out, "--steps", "128") == 0
    damage_newest_checkpoint(out)
    capsys.readouterr()
    resume = _resume_argv(out, 192)
    assert main(resume) == 2
    err = capsys.readouterr().err
    assert "--fallback" in err and len(err.strip().splitlines()) == 1
    assert main([*resume, "--fallback"]) == 0


def test_a_torn_event_line_is_ended_before_the_next_run_appends(tmp_path):
    import json as _json

    from aero_jax.hardware.logs import EventLog, read_events

    path = tmp_path / "events.jsonl"
    path.write_text('{"event": "a"}\n{"event": "half a li')  # a kill (a full disk) mid-line
    log = EventLog(path)
    log("resume", steps=64)
    log.close()
    lines = path.read_text().splitlines()
    assert _json.loads(lines[-1])["event"] == "resume" and lines[1] == '{"event": "half a li'
    assert [r["event"] for r in read_events(path)] == ["a", "resume"]


def test_a_file_fault_before_any_device_opened_says_nothing_was_driven(tmp_path, capsys, tiny_train):
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a path below a file cannot be created, for root too
    code = tiny_train(blocker / "run")
    err = capsys.readouterr().err.strip().splitlines()
    assert code in (1, 2) and len(err) == 1 and "stopped safely" not in err[0] and "events.jsonl" not in err[0], err


# --------------------------------------------------------------------------------------
# Issue 27: Ctrl-C at any point of the start-up, Ctrl-C repeated, a wrong zero on the command line
# --------------------------------------------------------------------------------------

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO / "results" / "reference" / "ablations"
TRAIN_ARGV = [
    "train",
    "--backend",
    "sim",
    "--no-realtime",
    "--n-steps",
    "64",
    "--batch-size",
    "32",
    "--n-epochs",
    "1",
    "--eval-freq",
    "100000",
    "--steps",
    "64",
    "--log-level",
    "WARNING",
]


def _launch(argv, out):
    import os
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-m", "aero_jax.hardware", *argv, "--out", str(out)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _events(out):
    path = out / "events.jsonl"
    return [e["event"] for e in read_events(path)] if path.is_file() else []


def _assert_interrupted_cleanly(proc, out):
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, (proc.returncode, stderr[-2000:])
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr[-2000:]
    events = _events(out)
    if "startup" in events:  # the device began to open: the stop ran, and it is the log's end
        assert "safe_stop" in events and events[-1] == "stopped", events
    else:
        assert "nothing was driven" in stderr, stderr[-2000:]
    return events


def _catches_sigint(pid: int) -> bool | None:
    """Whether process ``pid`` has a handler for SIGINT (Linux's /proc/PID/status, ``SigCgt``);
    None where that cannot be read."""
    import signal

    try:
        with open(f"/proc/{pid}/status") as fh:
            mask = next(line.split()[1] for line in fh if line.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return None
    return bool(int(mask, 16) >> (signal.SIGINT - 1) & 1)


def _wait_until_it_catches_sigint(proc, timeout_s: float = 120.0) -> None:
    """Wait until ``proc``, started with SIGINT ignored, installs its own handler (Python installs
    none for a signal it inherits ignored, so the first is the entry point's), or ends. Where
    /proc cannot tell, return at once."""
    import time

    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        caught = _catches_sigint(proc.pid)
        if caught is None or caught:
            return
        time.sleep(0.005)
    assert proc.poll() is not None, f"no SIGINT handler within {timeout_s} s"


@pytest.mark.parametrize("delay_s", [0.3, 1.5, 3.0])
def test_ctrl_c_at_any_point_of_the_start_up_exits_130_and_never_drives_on(delay_s, tmp_path):
    """The issue's probe: ``train`` on the twin, SIGINT ``delay_s`` after the entry point put its
    handler in. It landed in JAX's ``_xla_gc_callback`` ("Exception ignored ...
    KeyboardInterrupt") at 4 of 6 delays, and the device then opened and trained to the end, exit
    0. Now: exit 130 at every delay; a device that began to open was stopped (the event log ends
    with the stop), else nothing was driven."""
    import signal
    import time

    out = tmp_path / "run"
    # The delay counts from the entry point's own SIGINT handler (its first statement): before
    # it, a Ctrl-C meets Python's start-up (a traceback, or the default action: exit -2), which
    # no command can help. A fixed delay from the launch landed there on a loaded machine.
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited: the child starts ignoring it
    try:
        proc = _launch(TRAIN_ARGV, out)
    finally:
        signal.signal(signal.SIGINT, previous)
    _wait_until_it_catches_sigint(proc)
    time.sleep(delay_s)
    if proc.poll() is not None:
        pytest.skip(f"the run ended within {delay_s} s, before the interrupt")
    proc.send_signal(signal.SIGINT)
    events = _assert_interrupted_cleanly(proc, out)
    assert not (out / "summary.json").is_file() or "safe_stop" in events


@pytest.mark.parametrize("command", ["eval", "train"])
def test_ctrl_c_repeated_while_the_device_runs_exits_130_in_one_line(command, tmp_path):
    """A burst of Ctrl-Cs once the device has opened (the first starts the stop; the others land
    in the stop, in the CLI's handler and in Python's exit): ``eval`` exited -2 (a second
    KeyboardInterrupt escaped), ``train`` 130 plus an ``atexit ... KeyboardInterrupt`` traceback."""
    import signal
    import time

    out = tmp_path / "run"
    argv = (
        [
            "eval",
            "--backend",
            "sim",
            "--policy",
            str(REFERENCE),
            "--arm",
            "new_setting",
            "--seed",
            "0",
            "--log-level",
            "WARNING",
        ]
        if command == "eval"
        else [*TRAIN_ARGV[:-6], "--steps", "100000", "--eval-freq", "100000", "--log-level", "WARNING"]
    )
    proc = _launch(argv, out)
    deadline = time.monotonic() + 60
    while "opened" not in _events(out) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    for _ in range(40):  # 2 s of Ctrl-C every 50 ms, past the stop and into the exit
        if proc.poll() is not None:
            break
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
    events = _assert_interrupted_cleanly(proc, out)
    assert "safe_stop" in events


def test_a_wrong_zero_is_refused_on_the_command_line_before_any_drive(tmp_path, capsys):
    code = main(
        [
            "eval",
            *SIM,
            "--policy",
            str(REFERENCE),
            "--arm",
            "new_setting",
            "--fault",
            "slip@0",
            "--out",
            str(tmp_path / "ev"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "ZeroMismatch" in err[0] and "zero disagrees" in err[0], err
    assert not (tmp_path / "ev" / "eval_metrics.json").exists()


def test_a_wrong_zero_past_the_start_check_ends_training_at_its_start(tmp_path, capsys, tiny_train):
    """``--fault slip@0`` with the start check off: the beam never settles where the zero says; the
    run used to go on for 12.8 device-hours (then: two settle timeouts in a row ended it). Since
    issue 38 training starts only from a beam at rest at its zero: the first settle's timeout ends
    it, exit 1, nothing driven."""
    code = tiny_train(tmp_path / "run", "--fault", "slip@0", "--zero-tol-deg", "0", "--log-level", "ERROR")
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 1 and len(err) == 1 and "RecoveryLimitExceeded" in err[0] and "at start-up" in err[0], err
    assert sum(e["event"] == "settle_timeout" for e in read_events(tmp_path / "run" / "events.jsonl")) == 1
    rows = (tmp_path / "run" / "transitions.csv").read_text().splitlines()[1:]
    assert rows and not any(r.startswith("train,") for r in rows)
