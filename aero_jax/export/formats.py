"""The three export formats of a policy's deployed map (:class:`~aero_jax.learner.policy_files.DeployedMap`):
ONNX, C99 and npz with a JSON description. Each writes the whole map from the raw observation
to clipped volts::

    x     = obs / obs_scale                                   # observation scaling (ones when off)
    h     = tanh(... tanh(x @ W_0 + b_0) ... @ W_{n-1} + b_{n-1})
    mean  = h @ W_n + b_n                                     # the actor's mean, action units
    volts = clip(mean, -action_bound, action_bound) * action_gain
    volts = 0 where obs has a NaN or infinite entry           # NON_FINITE_VOLTS, in every format

with ``obs = (theta [rad], theta - theta_prev [rad per sample], r [rad])`` at the plant's
sample time (0.1 s) and ``volts`` in +-``max_voltage`` (24 V). float32 throughout, as trained.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from aero_jax.learner.policy_files import NON_FINITE_VOLTS, OBS_LAYOUT, DeployedMap, LoadedPolicy, finite_rows
from aero_jax.store.files import atomic_savez, atomic_write_bytes, atomic_write_text

FORMATS = ("onnx", "c", "npz")
DEFAULT_NAME = "aero_jax_policy"
"""The C function's default name (and the prefix of the header's macros, upper-cased)."""
ONNX_OPSET = 13
ONNX_IR_VERSION = 7
"""ONNX 1.8's IR with opset 13: read by onnxruntime >= 1.6 and MATLAB's importers."""
_C_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def outputs(fmt: str, out) -> list[Path]:
    """The files ``fmt`` writes for ``--out out``: ``F.onnx``; ``F.h`` and ``F.c``; ``F.npz``
    and ``F.json`` (a suffix of the format on ``out`` is accepted and not doubled)."""
    out = Path(out)
    suffixes = {"onnx": (".onnx",), "c": (".h", ".c"), "npz": (".npz", ".json")}[fmt]
    stem = out.with_suffix("") if out.suffix in suffixes else out
    return [stem.with_name(stem.name + s) for s in suffixes]


def description(policy: LoadedPolicy, source: dict | None = None) -> dict:
    """The deployed map in words and numbers (layer shapes, activations, scalings, clip, the
    observation's layout and units): the npz's JSON, the ONNX model's metadata."""
    m = policy.deployed
    n = len(m.layers)
    layers = [
        {
            "kernel": f"layer{i}_kernel",
            "bias": f"layer{i}_bias",
            "shape": list(k.shape),
            "activation": "tanh" if i < n - 1 else "linear",
        }
        for i, (k, _) in enumerate(m.layers)
    ]
    f = policy.env_params.formulation
    return {
        "what": "aero_jax deployed policy: raw observation -> clipped volts",
        "formula": "volts = clip(mlp(obs / obs_scale), -action_bound, action_bound) * action_gain; "
        "mlp: x @ kernel + bias per layer, tanh after all but the last",
        "source": {"arm": policy.arm, "seed": int(policy.seed), **(source or {})},
        "observation": {
            "shape": [3],
            "dtype": "float32",
            "layout": list(OBS_LAYOUT),
            "sample_time_s": float(policy.env_params.plant.dt),
            "note": "theta_prev is the pitch one sample earlier; r is the target pitch; angles from "
            "the level beam, positive up as in aero_jax's plant",
        },
        "normalize_observation": m.normalize_observation,
        "obs_scale": [float(v) for v in m.obs_scale],
        "layers": layers,
        "normalize_action": m.normalize_action,
        "action_bound": float(m.action_bound),
        "action_gain": float(m.action_gain),
        "clip": [-float(m.action_bound), float(m.action_bound)],
        "output": {"name": "volts", "shape": [1], "units": "V", "range": [-m.max_voltage, m.max_voltage]},
        "max_voltage": m.max_voltage,
        "non_finite_volts": NON_FINITE_VOLTS,
        "non_finite_note": "an observation with a NaN or infinite entry gives non_finite_volts (0 V) in every "
        "format: act, ONNX, npz and C (whose function also returns -1)",
        "log_std": [float(v) for v in np.asarray(policy.params["log_std"]).ravel()],
        "log_std_note": "the training Gaussian's log std in action units (not part of the deployed, deterministic map)",
        "pitch_limit_rad": float(f.pitch_limit),
    }


# --------------------------------------------------------------------------------------
# ONNX
# --------------------------------------------------------------------------------------


def onnx_model(m: DeployedMap, doc: dict | None = None):
    """The map as an ``onnx.ModelProto``: input ``obs [N, 3]``, output ``volts [N, 1]``
    (float32); Div, Gemm, Tanh, Clip, Mul of opset 13, and IsNaN, IsInf, Or, ReduceMax, Where for
    the 0 V of a row with a non-finite entry."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    def const(name, value):
        return numpy_helper.from_array(np.asarray(value, np.float32), name)

    inits = [const("obs_scale", m.obs_scale.reshape(1, 3))]
    nodes = [helper.make_node("Div", ["obs", "obs_scale"], ["x0"], name="observation_scaling")]
    x = "x0"
    n = len(m.layers)
    for i, (kernel, bias) in enumerate(m.layers):
        inits += [const(f"layer{i}_kernel", kernel), const(f"layer{i}_bias", bias)]
        z = f"z{i}" if i < n - 1 else "mean"
        nodes.append(helper.make_node("Gemm", [x, f"layer{i}_kernel", f"layer{i}_bias"], [z], name=f"layer{i}"))
        if i < n - 1:
            x = f"h{i}"
            nodes.append(helper.make_node("Tanh", [z], [x], name=f"tanh{i}"))
    inits += [
        const("action_low", -m.action_bound),
        const("action_high", m.action_bound),
        const("action_gain", m.action_gain),
    ]
    inits.append(const("non_finite_volts", NON_FINITE_VOLTS))
    nodes += [
        helper.make_node("Clip", ["mean", "action_low", "action_high"], ["action"], name="action_clip"),
        helper.make_node("Mul", ["action", "action_gain"], ["mapped"], name="action_to_volts"),
        # A row with a NaN or infinite entry gives NON_FINITE_VOLTS (0 V), as act, npz and C do.
        helper.make_node("IsNaN", ["obs"], ["obs_nan"], name="obs_is_nan"),
        helper.make_node("IsInf", ["obs"], ["obs_inf"], name="obs_is_inf"),
        helper.make_node("Or", ["obs_nan", "obs_inf"], ["obs_bad"], name="obs_non_finite"),
        helper.make_node("Cast", ["obs_bad"], ["obs_bad_f"], to=TensorProto.FLOAT, name="obs_bad_to_float"),
        helper.make_node("ReduceMax", ["obs_bad_f"], ["row_bad_f"], axes=[1], keepdims=1, name="row_non_finite"),
        helper.make_node("Cast", ["row_bad_f"], ["row_bad"], to=TensorProto.BOOL, name="row_bad_to_bool"),
        helper.make_node("Where", ["row_bad", "non_finite_volts", "mapped"], ["volts"], name="non_finite_to_0V"),
    ]
    graph = helper.make_graph(
        nodes,
        "aero_jax_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 3])],
        [helper.make_tensor_value_info("volts", TensorProto.FLOAT, ["N", 1])],
        initializer=inits,
        doc_string="obs = (theta [rad], theta - theta_prev [rad per 0.1 s], r [rad]) -> volts [V]",
    )
    model = helper.make_model(
        graph, producer_name="aero_jax", opset_imports=[helper.make_opsetid("", ONNX_OPSET)], ir_version=ONNX_IR_VERSION
    )
    if doc is not None:
        helper.set_model_props(model, {"aero_jax": json.dumps(doc, sort_keys=True)})
    onnx.checker.check_model(model, full_check=True)
    return model


def write_onnx(policy: LoadedPolicy, out, source: dict | None = None) -> list[Path]:
    (path,) = outputs("onnx", out)
    model = onnx_model(policy.deployed, description(policy, source))
    atomic_write_bytes(path, model.SerializeToString())
    return [path]


# --------------------------------------------------------------------------------------
# C99
# --------------------------------------------------------------------------------------


def _c_float(v) -> str:
    # 10 significant digits: the float32 back exactly (a decimal literal with the f suffix is
    # rounded once, to the nearest float).
    return f"{float(np.float32(v)):.9e}f"


def _c_array(name: str, a: np.ndarray) -> str:
    a = np.asarray(a, np.float32)
    if a.ndim == 1:
        body = ", ".join(_c_float(v) for v in a)
        return f"static const float {name}[{a.shape[0]}] = {{{body}}};\n"
    rows = ",\n".join("    {" + ", ".join(_c_float(v) for v in row) + "}" for row in a)
    return f"static const float {name}[{a.shape[0]}][{a.shape[1]}] = {{\n{rows}\n}};\n"


def c_sources(
    m: DeployedMap, name: str = DEFAULT_NAME, header_name: str | None = None, doc: dict | None = None
) -> tuple[str, str]:
    """``(header, source)`` of the C99 function ``int NAME(const float obs[3], float *volts)``.
    (Long because most of it is the two files' text, kept in one piece to read as C.)"""
    if not _C_IDENT.match(name):
        raise ValueError(f"--name {name!r}: not a C identifier (letters, digits, _; not starting with a digit)")
    macro = name.upper()
    header_name = header_name or f"{name}.h"
    guard = re.sub(r"[^A-Za-z0-9]", "_", header_name).upper()
    n = len(m.layers)
    width = max(max(k.shape[1] for k, _ in m.layers), 3)
    src = doc.get("source", {}) if doc else {}
    origin = " ".join(f"{k}={json.dumps(v)}" for k, v in src.items()) or "a LoadedPolicy"
    shape = "-".join(str(d) for d in [3] + [k.shape[1] for k, _ in m.layers])
    header = f"""/* {header_name}: a trained aero_jax policy, the raw observation -> the voltage [V].
 * Generated by aero_jax.export; C99, no allocation, libm's tanhf only.
 * Policy: {origin}
 *
 *   obs[0] = theta              pitch [rad]
 *   obs[1] = theta - theta_prev change of the pitch over the last sample [rad]
 *   obs[2] = r                  target pitch [rad]
 *
 * Call {name}(obs, &volts) once per sample ({macro}_SAMPLE_TIME_S s) with the pitch
 * measured now and one sample ago. volts gets the motor voltage, clipped to
 * +-{macro}_MAX_VOLTAGE. Returns 0, or -1 (and volts = 0) when an observation is NaN or
 * infinite (-1 too for a null pointer).
 * Network {shape}, tanh hidden layers;
 * observation scaling {"on" if m.normalize_observation else "off"};
 * action normalization {"on" if m.normalize_action else "off"}.
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define {macro}_OBS_DIM 3
#define {macro}_MAX_VOLTAGE {_c_float(m.max_voltage)}
#define {macro}_SAMPLE_TIME_S {_c_float(doc["observation"]["sample_time_s"] if doc else 0.1)}

int {name}(const float obs[3], float *volts);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""
    parts = [
        f"/* {name}: see {header_name}. Generated by aero_jax.export; do not edit. */\n",
        "#include <math.h>\n\n",
        f'#include "{header_name}"\n\n',
        _c_array("OBS_SCALE", m.obs_scale),
    ]
    for i, (kernel, bias) in enumerate(m.layers):
        parts += [_c_array(f"W{i}", kernel), _c_array(f"B{i}", bias)]
    parts += [
        f"static const float ACTION_BOUND = {_c_float(m.action_bound)};\n",
        f"static const float ACTION_GAIN = {_c_float(m.action_gain)};\n\n",
    ]
    body = [
        f"int {name}(const float obs[3], float *volts)\n{{\n",
        f"    float a[{width}], b[{width}];\n    float s;\n    int i, j;\n\n",
        "    if (volts == 0 || obs == 0) {\n        return -1;\n    }\n",
        "    for (i = 0; i < 3; ++i) {\n",
        "        if (!(obs[i] - obs[i] == 0.0f)) { /* NaN or infinite */\n",
        f"            *volts = {_c_float(NON_FINITE_VOLTS)}; /* NON_FINITE_VOLTS, as every format gives */\n"
        "            return -1;\n        }\n",
        "        a[i] = obs[i] / OBS_SCALE[i];\n    }\n",
    ]
    src_buf, dst_buf = "a", "b"
    for i, (kernel, _) in enumerate(m.layers):
        n_in, n_out = kernel.shape
        last = i == n - 1
        body.append(f"    /* layer {i}: {n_in} -> {n_out}{'' if last else ', tanh'} */\n")
        body.append(
            f"    for (j = 0; j < {n_out}; ++j) {{\n        s = B{i}[j];\n"
            f"        for (i = 0; i < {n_in}; ++i) {{\n            s += {src_buf}[i] * W{i}[i][j];\n        }}\n"
            f"        {dst_buf}[j] = {'s' if last else 'tanhf(s)'};\n    }}\n"
        )
        src_buf, dst_buf = dst_buf, src_buf
    body.append(
        f"    s = {src_buf}[0];\n"
        "    if (s > ACTION_BOUND) {\n        s = ACTION_BOUND;\n    } else if (s < -ACTION_BOUND) {\n"
        "        s = -ACTION_BOUND;\n    }\n    *volts = s * ACTION_GAIN;\n    return 0;\n}\n"
    )
    return header, "".join(parts) + "".join(body)


def write_c(policy: LoadedPolicy, out, source: dict | None = None, name: str = DEFAULT_NAME) -> list[Path]:
    h_path, c_path = outputs("c", out)
    header, source_text = c_sources(policy.deployed, name, h_path.name, description(policy, source))
    atomic_write_text(h_path, header)
    atomic_write_text(c_path, source_text)
    return [h_path, c_path]


# --------------------------------------------------------------------------------------
# npz + JSON
# --------------------------------------------------------------------------------------


def write_npz(policy: LoadedPolicy, out, source: dict | None = None) -> list[Path]:
    """``F.npz`` (the arrays, and the description as the JSON string ``description``) and
    ``F.json`` (the same description, for reading without numpy)."""
    npz_path, json_path = outputs("npz", out)
    m = policy.deployed
    doc = description(policy, source)
    arrays = {
        "obs_scale": m.obs_scale,
        "action_bound": np.float32(m.action_bound),
        "action_gain": np.float32(m.action_gain),
        "log_std": np.asarray(policy.params["log_std"], np.float32),
        "description": np.array(json.dumps(doc, sort_keys=True)),
    }
    for i, (kernel, bias) in enumerate(m.layers):
        arrays[f"layer{i}_kernel"], arrays[f"layer{i}_bias"] = kernel, bias
    atomic_savez(npz_path, **arrays)
    atomic_write_text(json_path, json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return [npz_path, json_path]


def npz_volts(path, obs) -> np.ndarray:
    """The map of an exported ``F.npz`` applied to raw ``obs [N, 3]`` (how a reader uses it)."""
    obs = np.asarray(obs, np.float32)
    with np.load(path) as z, np.errstate(invalid="ignore", over="ignore"):  # non-finite rows: replaced below
        doc = json.loads(str(z["description"]))
        x = obs / z["obs_scale"]
        for layer in doc["layers"]:
            x = x @ z[layer["kernel"]] + z[layer["bias"]]
            if layer["activation"] == "tanh":
                x = np.tanh(x)
        volts = (np.clip(x, -z["action_bound"], z["action_bound"]) * z["action_gain"])[:, 0]
        return np.where(finite_rows(obs), volts, np.float32(doc.get("non_finite_volts", NON_FINITE_VOLTS)))


def write(policy: LoadedPolicy, fmt: str, out, source: dict | None = None, name: str = DEFAULT_NAME) -> list[Path]:
    """Write ``policy``'s deployed map as ``fmt`` (one of :data:`FORMATS`) to ``out``; returns
    the paths written (:func:`outputs`)."""
    if fmt == "onnx":
        return write_onnx(policy, out, source)
    if fmt == "c":
        return write_c(policy, out, source, name)
    if fmt == "npz":
        return write_npz(policy, out, source)
    raise ValueError(f"--format {fmt!r}: unknown; valid formats: {', '.join(FORMATS)}")
