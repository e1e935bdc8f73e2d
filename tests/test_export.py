"""``python -m aero_jax.export``: the ONNX model (run by onnxruntime), the C99 function (compiled
with ``cc``) and the npz agree with the environment's own JAX computation of the deployed map
and with ``LoadedPolicy.act`` on 1,000 random observations; bad input is one line, exit 2."""

from __future__ import annotations

import ctypes
import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.export import cli, formats
from aero_jax.learner import networks
from aero_jax.learner.policy_files import load_policy, save_policies
from aero_jax.task import env as env_lib
from aero_jax.task import formulation as fm

TOL_V = 5e-5
"""The exports against JAX and numpy [V]: float32 rounding, 26 ulp at 24 V (2 ppm of the range).

1e-5 V is below what two float32 computations of one policy agree to: XLA's tanh is off by up
to 4 ulp (numpy's 1.4), and the head's sum reaches the volts times weights of a few V per unit.
Measured on 1,000 random observations: up to 1.3e-5 V on this file's policies (C against JAX),
3.1e-5 V over 60 trained 64x64 reference policies (each of JAX, numpy, onnxruntime and the C
function up to 2.4e-5 V from the float64 value of the same float32 map)."""

ARMS = {  # every combination of the two scalings, and another amplifier range
    "baseline": ("baseline", {}),
    "new_setting": ("new_setting", {}),
    "obs_norm_12V": ("baseline", {"normalize_observation": True, "max_voltage": 12.0}),
    "act_norm": ("baseline", {"normalize_action": True}),
}
HIDDEN = (16, 16)
N_SEEDS = 2
N_OBS = 1000


def _draws(n=N_OBS, seed=0):
    """(theta, theta_prev, r) [rad] over the travel: +-60 deg, steps up to 0.3 rad, +-40 deg."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.05, 1.05, n).astype(np.float32)
    prev = (theta - rng.uniform(-0.3, 0.3, n)).astype(np.float32)
    r = rng.uniform(-0.7, 0.7, n).astype(np.float32)
    return theta, prev, r


def _raw_obs(theta, prev, r):
    return np.stack([theta, theta - prev, r], axis=-1)  # float32 differences, as the env forms them


@jax.jit
def _jax_volts(params, env_params, theta, prev, r):
    """The environment's own computation: observe, networks.action_mean, action_to_voltage."""
    f = env_params.formulation
    mean = networks.action_mean(params, fm.observe(f, theta, prev, r))
    return fm.action_to_voltage(f, mean[..., 0])


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, pd_policies):
    # Most of the random observations saturate the Box with these gains, a good part does not.
    out = tmp_path_factory.mktemp("sweep")
    specs = {arm: {"preset": p, "overrides": o} for arm, (p, o) in ARMS.items()}
    formulations = [env_lib.make_params(p, **o).formulation for p, o in ARMS.values()]
    save_policies(out, pd_policies(formulations, N_SEEDS, HIDDEN, key_offset=100), list(ARMS), specs, N_SEEDS, HIDDEN)
    return out


def _export(sweep, arm, fmt, out, *extra, seed=1):
    rc = cli.main([str(sweep), "--arm", arm, "--seed", str(seed), "--format", fmt, "--out", str(out), *extra])
    assert rc == 0
    return formats.outputs(fmt, out)


def _references(sweep, arm, seed=1):
    policy = load_policy(sweep, arm, seed)
    theta, prev, r = _draws()
    obs = _raw_obs(theta, prev, r)
    jv = np.asarray(_jax_volts(jax.tree.map(jnp.asarray, policy.params), policy.env_params, theta, prev, r))
    act = policy.act(obs)
    vmax = policy.env_params.formulation.max_voltage
    # The test's observations reach both sides of the clip.
    assert np.sum(np.abs(jv) == np.float32(vmax)) > 20 and np.sum(np.abs(jv) < 0.5 * vmax) > 20
    assert np.max(np.abs(act - jv)) <= TOL_V
    return policy, obs, jv, act


@pytest.mark.parametrize("arm", sorted(ARMS))
def test_onnx_equals_jax_and_act(sweep, arm, tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    policy, obs, jv, act = _references(sweep, arm)
    (path,) = _export(sweep, arm, "onnx", tmp_path / "policy")
    assert path == tmp_path / "policy.onnx"
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert [o.version for o in model.opset_import] == [formats.ONNX_OPSET] and 13 <= formats.ONNX_OPSET <= 17
    doc = json.loads({p.key: p.value for p in model.metadata_props}["aero_jax"])
    assert doc["source"]["arm"] == arm and doc["source"]["seed"] == 1
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"] and [o.name for o in sess.get_outputs()] == ["volts"]
    volts = sess.run(["volts"], {"obs": obs})[0]
    assert volts.shape == (N_OBS, 1) and volts.dtype == np.float32
    d_jax, d_act = np.max(np.abs(volts[:, 0] - jv)), np.max(np.abs(volts[:, 0] - act))
    assert d_jax <= TOL_V and d_act <= TOL_V, (d_jax, d_act)
    one = sess.run(["volts"], {"obs": obs[:1]})[0]
    assert one.shape == (1, 1) and abs(one[0, 0] - act[0]) <= TOL_V


def _compile(c_path: Path, tmp_path: Path) -> Path:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc)")
    flags = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2"]
    obj = tmp_path / "policy.o"
    subprocess.run([cc, *flags, "-c", str(c_path), "-o", str(obj)], check=True, capture_output=True)
    if shutil.which("nm"):  # self-contained: of libc/libm only tanhf, nothing allocated
        undefined = subprocess.run(["nm", "-u", str(obj)], check=True, capture_output=True, text=True).stdout.split()
        assert [u for u in undefined if u != "U"] == ["tanhf"]
    lib = tmp_path / "libpolicy.so"
    subprocess.run(
        [cc, *flags, "-fPIC", "-shared", str(c_path), "-o", str(lib), "-lm"], check=True, capture_output=True
    )
    return lib


@pytest.mark.parametrize("arm", sorted(ARMS))
def test_c_equals_jax_and_act(sweep, arm, tmp_path):
    policy, obs, jv, act = _references(sweep, arm)
    h_path, c_path = _export(sweep, arm, "c", tmp_path / "policy.c", "--name", "pitch_policy")
    assert (h_path.name, c_path.name) == ("policy.h", "policy.c")
    header, source = h_path.read_text(), c_path.read_text()
    assert "int pitch_policy(const float obs[3], float *volts);" in header
    assert "static const float W0[3][16]" in source and "alloc" not in source
    lib = ctypes.CDLL(str(_compile(c_path, tmp_path)))
    fn = lib.pitch_policy
    fn.argtypes = [ctypes.POINTER(ctypes.c_float), ctypes.POINTER(ctypes.c_float)]
    fn.restype = ctypes.c_int
    out = ctypes.c_float()
    volts = np.empty(N_OBS, np.float32)
    for k, o in enumerate(obs):
        assert fn((ctypes.c_float * 3)(*o), ctypes.byref(out)) == 0
        volts[k] = out.value
    d_jax, d_act = np.max(np.abs(volts - jv)), np.max(np.abs(volts - act))
    assert d_jax <= TOL_V and d_act <= TOL_V, (d_jax, d_act)
    for bad in (float("nan"), float("inf")):
        out.value = 5.0
        assert fn((ctypes.c_float * 3)(0.1, bad, 0.0), ctypes.byref(out)) == -1 and out.value == 0.0


@pytest.mark.parametrize("arm", ["new_setting", "obs_norm_12V"])
def test_npz_and_its_description(sweep, arm, tmp_path):
    policy, obs, jv, act = _references(sweep, arm)
    npz_path, json_path = _export(sweep, arm, "npz", tmp_path / "policy.npz")
    assert (npz_path.name, json_path.name) == ("policy.npz", "policy.json")
    np.testing.assert_array_equal(formats.npz_volts(npz_path, obs), act)  # same numpy operations
    doc = json.loads(json_path.read_text())
    with np.load(npz_path) as z:  # no pickles needed to read it
        assert json.loads(str(z["description"])) == doc
        for i, layer in enumerate(doc["layers"]):
            np.testing.assert_array_equal(z[layer["kernel"]], policy.params["actor"][f"Dense_{i}"]["kernel"])
            assert list(z[layer["kernel"]].shape) == layer["shape"]
    f = policy.env_params.formulation
    assert [layer["shape"] for layer in doc["layers"]] == [[3, 16], [16, 16], [16, 1]]
    assert [layer["activation"] for layer in doc["layers"]] == ["tanh", "tanh", "linear"]
    assert doc["observation"]["layout"] == ["theta [rad]", "theta - theta_prev [rad per step]", "r [rad]"]
    assert doc["observation"]["sample_time_s"] == pytest.approx(0.1)
    assert doc["normalize_observation"] is True
    assert doc["obs_scale"] == pytest.approx([f.pitch_scale, f.velocity_scale, f.pitch_scale])
    assert doc["output"]["range"] == [-f.max_voltage, f.max_voltage]
    bound = 1.0 if f.normalize_action else f.max_voltage
    assert doc["clip"] == [-bound, bound] and doc["action_gain"] == f.max_voltage / bound
    assert doc["source"] == {
        "arm": arm,
        "seed": 1,
        "dir": str(sweep),
        "preset": ARMS[arm][0],
        "overrides": ARMS[arm][1],
    }


# #37 item 11: a non-finite observation gives 0 V in every format (act gave NaN V for a NaN and
# +-24 V for +-inf, as ONNX and npz did; only C gave 0 V).
_NON_FINITE = np.array(
    [
        [np.nan, 0.0, 0.1],
        [0.1, np.inf, 0.0],
        [0.1, 0.0, -np.inf],
        [np.inf, -np.inf, np.nan],
        [1e30, 0.0, -1e30],
        [0.2, 0.0, 0.0],
    ],
    np.float32,
)  # the last two rows are finite


def _non_finite_want(policy):
    finite = policy.deployed.mean(_NON_FINITE[4:])  # the finite rows: the map as usual
    volts = np.clip(finite[:, 0], -policy.deployed.action_bound, policy.deployed.action_bound)
    return np.concatenate([np.zeros(4, np.float32), volts * policy.deployed.action_gain])


@pytest.mark.parametrize("arm", ["baseline", "act_norm"])
def test_a_non_finite_observation_gives_0_volts_in_act_and_predict(sweep, arm):
    policy = load_policy(sweep, arm, 1)
    want = _non_finite_want(policy)
    assert abs(want[4]) == policy.env_params.formulation.max_voltage  # +-1e30 saturates: finite, not 0
    np.testing.assert_array_equal(policy.act(_NON_FINITE), want)
    assert [float(policy.act(o)) for o in _NON_FINITE[:4]] == [0.0] * 4
    action, _ = policy.predict(_NON_FINITE)
    assert action.shape == (6, 1) and action[:4, 0].tolist() == [0.0] * 4
    np.testing.assert_array_equal(action[4:, 0] * policy.deployed.action_gain, want[4:])


def test_a_non_finite_observation_gives_0_volts_in_onnx(sweep, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    policy = load_policy(sweep, "baseline", 1)
    (path,) = _export(sweep, "baseline", "onnx", tmp_path / "policy")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    volts = sess.run(["volts"], {"obs": _NON_FINITE})[0][:, 0]
    np.testing.assert_allclose(volts, _non_finite_want(policy), atol=TOL_V, rtol=0)
    assert volts[:4].tolist() == [0.0] * 4


def test_a_non_finite_observation_gives_0_volts_in_npz(sweep, tmp_path):
    policy = load_policy(sweep, "new_setting", 1)
    npz_path, json_path = _export(sweep, "new_setting", "npz", tmp_path / "policy")
    np.testing.assert_array_equal(formats.npz_volts(npz_path, _NON_FINITE), _non_finite_want(policy))
    assert json.loads(json_path.read_text())["non_finite_volts"] == 0.0


def test_a_non_finite_observation_gives_0_volts_in_c(sweep, tmp_path):
    policy = load_policy(sweep, "baseline", 1)
    _, c_path = _export(sweep, "baseline", "c", tmp_path / "policy")
    fn = ctypes.CDLL(str(_compile(c_path, tmp_path))).aero_jax_policy
    fn.argtypes = [ctypes.POINTER(ctypes.c_float), ctypes.POINTER(ctypes.c_float)]
    out, got, codes = ctypes.c_float(), [], []
    for o in _NON_FINITE:
        out.value = 5.0
        codes.append(fn((ctypes.c_float * 3)(*o), ctypes.byref(out)))
        got.append(out.value)
    assert codes == [-1, -1, -1, -1, 0, 0]
    np.testing.assert_allclose(got, _non_finite_want(policy), atol=TOL_V, rtol=0)


def test_the_module_runs_and_force_overwrites(sweep, tmp_path):
    out = tmp_path / "sub" / "p"
    cmd = [
        sys.executable,
        "-m",
        "aero_jax.export",
        str(sweep),
        "--arm",
        "baseline",
        "--format",
        "npz",
        "--out",
        str(out),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"wrote {out}.npz, {out}.json: baseline seed 0 of ")
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "pass --force" in again.stderr
    assert cli.main([str(sweep), "--arm", "baseline", "--format", "npz", "--out", str(out), "--force"]) == 0


@pytest.mark.parametrize(
    "args, match",
    [
        (["--arm", "nope", "--format", "c"], "unknown arm 'nope'; valid arms: baseline, new_setting"),
        (["--arm", "baseline", "--seed", "2", "--format", "c"], r"seed 2 out of range; valid seeds: 0\.\.1"),
        (["--format", "c"], r"pick the run with --arm \(one of: baseline"),
        (["--arm", "baseline", "--format", "pdf"], "argument --format: invalid choice: 'pdf'"),
        (["--arm", "baseline", "--format", "c", "--name", "2x"], "--name '2x': not a C identifier"),
        (["--arm", "baseline"], "the following arguments are required: --format"),
    ],
)
def test_bad_input_is_one_line_exit_2(sweep, tmp_path, capsys, args, match):
    import re

    out = tmp_path / "p"
    assert cli.main([str(sweep), *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("python -m aero_jax.export: error: ")
    assert re.search(match, err), err
    assert list(tmp_path.iterdir()) == []


def test_bad_directories_are_one_line_exit_2(sweep, tmp_path, capsys):
    (tmp_path / "hw").mkdir()
    (tmp_path / "hw" / "run.json").write_text("{}")
    (tmp_path / "empty").mkdir()
    (tmp_path / "taken.onnx").write_text("")
    (tmp_path / "adir.h").mkdir()
    cases = [
        ([str(tmp_path / "missing"), "--format", "c", "--out", str(tmp_path / "o")], "missing: no such directory"),
        ([str(tmp_path / "hw"), "--format", "c", "--out", str(tmp_path / "o")], "a hardware run; export reads a sweep"),
        ([str(tmp_path / "empty"), "--format", "c", "--out", str(tmp_path / "o")], "no policies.json"),
        (
            [str(sweep), "--arm", "baseline", "--format", "onnx", "--out", str(tmp_path / "taken")],
            "taken.onnx exists; pass --force to overwrite",
        ),
        ([str(sweep), "--arm", "baseline", "--format", "c", "--out", str(tmp_path / "adir")], "adir.h is a directory"),
        # #37 item 7: tracebacks once
        ([str(sweep), "--arm", "baseline", "--format", "onnx", "--out", "/proc/x"], "--out /proc/x: cannot write in"),
        (
            [str(sweep), "--arm", "baseline", "--format", "npz", "--out", str(tmp_path / "taken.onnx" / "sub")],
            "taken.onnx is a file, not a folder",
        ),
        # a folder: Path("dir/") is Path("dir"), and the files went to dir.onnx beside it, exit 0
        (
            [str(sweep), "--arm", "baseline", "--format", "onnx", "--out", str(tmp_path / "hw") + "/"],
            "name the file to write",
        ),
        (
            [str(sweep), "--arm", "baseline", "--format", "onnx", "--out", str(tmp_path / "hw")],
            "name the file to write",
        ),
        ([str(sweep), "--arm", "baseline", "--format", "onnx", "--out", ""], "name the file to write"),
    ]
    for argv, match in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and match in err, err
    assert not (tmp_path / "o.h").exists() and (tmp_path / "taken.onnx").read_text() == ""
    assert not (tmp_path / "hw.onnx").exists()


REFERENCE = Path(__file__).resolve().parent.parent / "results" / "reference" / "ablations"


@pytest.mark.filterwarnings("ignore::aero_jax.store.checkpointer.CheckpointWarning")
@pytest.mark.skipif(not (REFERENCE / "policies.json").is_file(), reason="no committed reference study")
def test_a_trained_reference_policy(tmp_path):
    """A trained 3-64-64-1 policy of the committed study (New setting, seed 0): ONNX and C
    against the environment's JAX computation and ``act``."""
    policy = load_policy(REFERENCE, "new_setting", 0)
    theta, prev, r = _draws()
    obs = _raw_obs(theta, prev, r)
    jv = np.asarray(_jax_volts(jax.tree.map(jnp.asarray, policy.params), policy.env_params, theta, prev, r))
    act = policy.act(obs)
    found = {"act": act}
    if shutil.which("cc"):
        _, c_path = formats.write_c(policy, tmp_path / "ref")
        fn = ctypes.CDLL(str(_compile(c_path, tmp_path))).aero_jax_policy
        out = ctypes.c_float()
        found["c"] = np.array(
            [(fn((ctypes.c_float * 3)(*o), ctypes.byref(out)), out.value)[1] for o in obs], np.float32
        )
    if importlib.util.find_spec("onnx") and importlib.util.find_spec("onnxruntime"):
        import onnxruntime as ort

        (path,) = formats.write_onnx(policy, tmp_path / "ref")
        found["onnx"] = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
            ["volts"], {"obs": obs}
        )[0][:, 0]
    for name, volts in found.items():
        assert np.max(np.abs(volts - jv)) <= TOL_V and np.max(np.abs(volts - act)) <= TOL_V, name


def test_a_full_disk_during_the_write_is_one_line_exit_1(sweep, tmp_path, capsys, monkeypatch):
    import errno

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "p.onnx"))

    monkeypatch.setattr(formats, "write", full)
    assert cli.main([str(sweep), "--arm", "baseline", "--format", "onnx", "--out", str(tmp_path / "p")]) == 1
    err = capsys.readouterr().err
    assert "the write failed (No space left on device" in err and len(err.strip().splitlines()) == 1
