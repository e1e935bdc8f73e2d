"""The benchmark's report: ``bench.md``, ``bench.json`` and ``scaling.png`` from the measurements
of :mod:`aero_jax.tools.bench`, and ``--rerender`` (the same files again from a saved
``bench.json``, by the current report code).

``bench.json`` keys the lever measurements by their descriptions (the report's rows, the form
every saved ``bench.json`` has); in memory they are keyed by :data:`bench_levers.LEVERS`' ids.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import numpy as np

from aero_jax.store import provenance
from aero_jax.store.files import FileFormatError, atomic_save_figure, atomic_write_text, pyplot, read_json
from aero_jax.sweep import parallel
from aero_jax.tools import bench_stats
from aero_jax.tools.bench_levers import (
    CORES,
    GROUPINGS,
    LAYOUT_LEVERS,
    LEVERS,
    PRECISIONS,
    STUDY_ITERATIONS,
    STUDY_RUNS,
)

STUDY_STEPS_PER_RUN = STUDY_ITERATIONS * 2048
"""Env steps of one run of the study (489 rollouts of 2,048: SB3's 1,000,000 rounded up)."""

KERNEL_ORDER = [
    "runs",
    "permutation_jax_ms",
    "permutation_aero_jax_ms",
    "hidden_layer_grad_autodiff_us",
    "hidden_layer_grad_custom_vjp_us",
    "hidden_layer_grad_bf16_us",
    *[
        f"gflops {n}{b}"
        for b in ("", ", bf16 operands")
        for n in ("forward x W", "input gradient g W^T", "weight gradient x^T g")
    ],
]
"""The order of :func:`bench_parts.kernel_times`'s keys (a key-sorted bench.json lost it)."""


def project_study(rows: list[dict], precision: str, runs_at_once: int) -> dict | None:
    """The full study's projected wall time [s] at ``precision`` when trained ``runs_at_once``
    runs at a time, from the scaling row of that many runs: compile + groups x 489 x its time
    per iteration (None without that row)."""
    row = next((r for r in rows if r["runs"] == runs_at_once and r.get("precision", "f32") == precision), None)
    if row is None:
        return None
    groups = -(-STUDY_RUNS // runs_at_once)
    return {
        "precision": precision,
        "runs_at_once": runs_at_once,
        "groups": groups,
        "s_per_iteration": row["s_per_iteration"],
        "compile_s": row["compile_s"],
        "projected_s": row["compile_s"] + groups * STUDY_ITERATIONS * row["s_per_iteration"],
    }


def _study_projections(rows: list[dict]) -> list[dict]:
    """:func:`project_study` for every precision of ``rows``, at the sweep's default grouping and
    all 150 at once (where the rows have them)."""
    precisions = list(dict.fromkeys(r.get("precision", "f32") for r in rows))
    at_once = dict.fromkeys([parallel.default_runs_at_once(STUDY_RUNS), STUDY_RUNS])
    projections = [project_study(rows, prec, n) for prec in precisions for n in at_once]
    return [p for p in projections if p]


def write_report(
    rows: list[dict],
    levers: dict,
    sb3: float | None,
    out: Path,
    parts: dict | None = None,
    kernels: dict | None = None,
    rejax: dict | None = None,
    studies: list[dict] | None = None,
    grouping: dict | None = None,
    command: list[str] | None = None,
    peers: dict | None = None,
    load: dict | None = None,
) -> str:
    """``bench.md``, ``bench.json`` and ``scaling.png`` in ``out``; returns the markdown.
    ``levers`` maps a :data:`~aero_jax.tools.bench_levers.LEVERS` id (or any other name, shown as it is)
    to its row, ``parts`` a precision to :func:`bench_parts.component_times`, ``rejax`` a run
    count to :func:`bench.rejax_worker`'s row; ``studies`` are :func:`bench.measured_study`'s
    dicts, ``grouping`` is :func:`bench.measure_grouping`'s; ``command`` the benchmark's
    arguments (default: this process's); ``peers`` :func:`bench._row`'s of ``sb3``, ``sbx`` and
    ``sbx x2``; ``load`` :func:`bench.load`'s before and after. A row measured in interleaved
    rounds (``rounds``, ``interval``) shows its median and 95 % interval, and each ratio its
    paired interval (:mod:`aero_jax.tools.bench_stats`)."""
    out.mkdir(parents=True, exist_ok=True)
    rejax = {int(n): r for n, r in (rejax or {}).items()}  # JSON keys are strings
    grouping = {int(g): v for g, v in grouping.items()} if grouping else None
    command = sys.argv[1:] if command is None else command
    projections = _study_projections(rows)
    lines = (
        _scaling_lines(rows, command)
        + _load_lines(load)
        + _peer_lines(rows, rejax, sb3)
        + _one_run_peer_lines(peers or {}, rows)
        + _projection_lines(projections)
        + _one_against_full_lines(rows)
        + _study_lines(rows, studies)
        + _grouping_lines(grouping)
        + _lever_lines(levers)
        + _layout_lines(levers)
        + _component_lines(parts)
        + _kernel_lines(kernels)
    )
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "bench.md", text)
    # Not key-sorted: the order of the levers, groupings and kernels is the report's order.
    atomic_write_text(
        out / "bench.json",
        json.dumps(
            {
                "machine": provenance.machine(),
                "command": command,
                "rows": rows,
                "rejax": rejax,
                "sb3_steps_per_s": sb3,
                "projections": projections,
                "studies": studies,
                "grouping": grouping,
                "levers": {_lever_label(k): v for k, v in levers.items()},
                "components": parts,
                "kernels": kernels,
                "peers": peers,
                "load": load,
            },
            indent=2,
            default=str,
        )
        + "\n",
    )
    _plot(rows, rejax, sb3, out / "scaling.png")
    return text


def _lever_label(key: str) -> str:
    """The report's (and ``bench.json``'s) name of a lever: its description; other names as they are."""
    return LEVERS[key].description if key in LEVERS else key


def _scaling_lines(rows: list[dict], command: list[str]) -> list[str]:
    """The title, machine and command, and the scaling table (one row per worker)."""
    kinds = sorted({r["device_kind"] for r in rows if "device_kind" in r}) or ["unknown"]
    lines = [
        "# aero_jax benchmark",
        "",
        f"Machine: {provenance.machine()}; XLA devices: {', '.join(kinds)}.",
        f"Command: `python -m aero_jax.bench {' '.join(command)}`; every row is one worker process of its "
        "own, all measured in this one run.",
        "",
        "| parallel runs | precision | XLA devices | env-steps/s (aggregate, with updates and evaluations) | "
        "s per PPO iteration | compile [s] | peak RSS [GiB] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['runs']} | {r.get('precision', 'f32')} | {r.get('devices', '?')} | {r['steps_per_s']:,.0f} | "
            f"{_s(r)} | {r['compile_s']:.1f} | {r['peak_rss_gib']:.2f} |"
        )
    rounds = {len(r["rounds"]) for r in rows if "rounds" in r}
    if rounds:
        lines += [
            "",
            f"Every compared row was measured in {', '.join(map(str, sorted(rounds)))} interleaved rounds "
            "(each round times every row once, in the same order; one compiled worker per row): a time is "
            "the median of the rounds and, in brackets, the 95 % bootstrap interval of that median; a ratio "
            "is the median of the rounds' paired ratios with its interval, and two rows whose ratio's "
            "interval holds 1 cannot be told apart."
            + (" With 3 rounds an interval is the range of the rounds." if rounds == {3} else ""),
        ]
    fit = memory_per_run(rows)
    if fit is not None:
        base, per_run = fit
        lines += [
            "",
            f"Memory: the peak resident memory of the f32 rows grows by {per_run * 1024:.2f} MiB per run "
            f"from {base:.2f} GiB (least squares), about {1 / per_run:,.0f} runs per GiB "
            "(the sweep's grouping rule: `aero_jax.sweep.parallel.RUN_BYTES`).",
        ]
    return lines


def _s(r: dict, key: str = "s_per_iteration", digits: int = 3) -> str:
    """A row's time: ``median [low, high]`` where it was measured in rounds, else the value."""
    if "interval" in r:
        lo, hi = r["interval"]
        return f"{r[key]:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
    return f"{r[key]:.{digits}f}"


def _ratio(num: dict, den: dict, invert: bool = False) -> dict | None:
    """The paired ratio ``num / den`` of two rows' rounds (``den / num`` with ``invert``), or
    None where either was not measured in rounds."""
    if "rounds" not in num or "rounds" not in den:
        return None
    a, b = (den["rounds"], num["rounds"]) if invert else (num["rounds"], den["rounds"])
    return bench_stats.paired_ratio(a, b)


def _ratio_cell(ratio: dict, bold: bool = False) -> str:
    med = f"{ratio['median']:.2f}x"
    text = f"{f'**{med}**' if bold else med} [{ratio['low']:.2f}, {ratio['high']:.2f}]"
    return text + ("" if bench_stats.distinguishable(ratio) else " (cannot be told apart)")


def _load_lines(load: dict | None) -> list[str]:
    """The machine's load when the benchmark started and ended."""
    if not load:
        return []
    parts = []
    for when in ("before", "after"):
        lv = (load.get(when) or {}).get("loadavg")
        if lv:
            parts.append(f"{when} {lv[0]:.2f} / {lv[1]:.2f} / {lv[2]:.2f}")
    cores = (load.get("before") or {}).get("cores", CORES)
    return [
        "",
        f"Load (1 / 5 / 15-minute load averages on {cores} cores): {'; '.join(parts)}. The machine is shared "
        "(other engineers' tests and a background study): every time here is an upper bound of what the "
        "code costs, and the ranking is only as good as the interleaving.",
    ]


def memory_per_run(rows: list[dict]) -> tuple[float, float] | None:
    """``(base GiB, GiB per run)``: the least-squares line of the f32 rows' peak resident memory
    against their run count; None with fewer than two run counts."""
    pts = [(r["runs"], r["peak_rss_gib"]) for r in rows if r.get("precision", "f32") == "f32" and "peak_rss_gib" in r]
    if len({n for n, _ in pts}) < 2:
        return None
    n, gib = (np.asarray(v, float) for v in zip(*pts))
    slope, base = np.polyfit(n, gib, 1)
    return float(base), float(slope)


def _peer_lines(rows: list[dict], rejax: dict, sb3: float | None) -> list[str]:
    """aero_jax (f32, the study's numbers) beside rejax at each run count, and one SB3 process."""
    f32 = {r["runs"]: r for r in rows if r.get("precision", "f32") == "f32"}
    if not (rejax or sb3) or not f32:
        return []
    lines = [
        "",
        "## Side by side with the peers (aero_jax in f32)",
        "",
        "| parallel runs | aero_jax s per iteration | rejax s per iteration | aero_jax / rejax speed | "
        "aero_jax / one SB3 process (env-steps/s) |",
        "|---|---|---|---|---|",
    ]
    for n, r in f32.items():
        rj = rejax.get(n)
        paired = _ratio(rj, r) if rj else None
        cells = [
            str(n),
            _s(r),
            _s(rj) if rj else "-",
            (_ratio_cell(paired, bold=True) if paired else f"**{rj['s_per_iteration'] / r['s_per_iteration']:.2f}x**")
            if rj
            else "-",
            f"{r['steps_per_s'] / sb3:.0f}x" if sb3 else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if rejax:
        lines += [
            "",
            "rejax: `rejax.PPO` with SB3's shapes (2,048 steps, 10 epochs x 32 minibatches of 64, "
            "64-64 tanh, clipping, GAE) on `aero_jax.gymnax` (New setting), `jit(vmap(train))` over the runs, "
            "XLA's default CPU settings, evaluations left out.",
        ]
    if sb3:
        lines += [
            "",
            f"SB3 PPO at its defaults on the same dynamics (aero_jax.gym, 1 torch thread, one process): "
            f"{sb3:,.0f} env-steps/s.",
        ]
    return lines


def _one_run_peer_lines(peers: dict, rows: list[dict]) -> list[str]:
    """SB3 and SBX (one run per process) in env-steps/s, and the 150-run study they project to
    with one process and, for SBX, two side by side."""
    if not peers:
        return []
    full = next((r for r in rows if r["runs"] == STUDY_RUNS and r.get("precision", "f32") == "f32"), None)
    lines = [
        "",
        "## The one-run-per-process peers (SB3's API, PPO at SB3's defaults, `aero_jax.gym`)",
        "",
        f"| library | processes | env-steps/s (all processes) | the {STUDY_RUNS}-run study [h] "
        f"({STUDY_RUNS} x {STUDY_STEPS_PER_RUN:,} steps) |"
        + (" aero_jax f32 at 150 runs against it |" if full else ""),
        "|---|---|---|---|" + ("---|" if full else ""),
    ]
    names = {"sb3": ("SB3 (torch, 1 thread)", 1), "sbx": ("SBX (JAX)", 1), "sbx x2": ("SBX (JAX)", 2)}
    for key, (label, procs) in names.items():
        if key not in peers:
            continue
        p = peers[key]
        lo, hi = p.get("interval", [p["steps_per_s"]] * 2)
        hours = STUDY_RUNS * STUDY_STEPS_PER_RUN / p["steps_per_s"] / 3600
        cell = f"{p['steps_per_s']:,.0f} [{lo:,.0f}, {hi:,.0f}]" if "interval" in p else f"{p['steps_per_s']:,.0f}"
        row = (
            f"| {label} | {procs} | {cell} | {hours:.1f} [{STUDY_RUNS * STUDY_STEPS_PER_RUN / hi / 3600:.1f}, "
            f"{STUDY_RUNS * STUDY_STEPS_PER_RUN / lo / 3600:.1f}] |"
        )
        if full:
            row += f" {full['steps_per_s'] / p['steps_per_s']:.0f}x |"
        lines.append(row)
    lines += [
        "",
        f"Each round learns {peers[next(iter(peers))].get('n_steps', 2048) * 2:,} steps per process after a "
        "warm-up rollout and update (SBX's compilation); two SBX processes start each round together, and "
        "their env-steps/s are summed.",
    ]
    return lines


def _projection_lines(projections: list[dict]) -> list[str]:
    """The full study's projected wall time, per precision and grouping."""
    if not projections:
        return []
    default_group = parallel.default_runs_at_once(STUDY_RUNS)
    lines = [
        "",
        f"## The full study ({STUDY_RUNS} runs x {STUDY_ITERATIONS} iterations)",
        "",
        "| precision | runs at once | projected [min] | from |",
        "|---|---|---|---|",
    ]
    for pr in projections:
        default = " (the sweep's default here)" if pr["runs_at_once"] == default_group else ""
        lines.append(
            f"| {pr['precision']} | {pr['runs_at_once']} x {pr['groups']}{default} | "
            f"**{pr['projected_s'] / 60:.1f}** | {pr['compile_s']:.0f} s compile + {pr['groups']} x "
            f"{STUDY_ITERATIONS} x {pr['s_per_iteration']:.3f} s |"
        )
    return lines


def _one_against_full_lines(rows: list[dict]) -> list[str]:
    """150 runs in one program against 1 run (f32), where both were measured."""
    one = next((r for r in rows if r["runs"] == 1 and r.get("precision", "f32") == "f32"), None)
    full = next((r for r in rows if r["runs"] == STUDY_RUNS and r.get("precision", "f32") == "f32"), None)
    if not (one and full):
        return []
    return [
        "",
        f"{STUDY_RUNS} runs in one program against 1 run: "
        f"{full['steps_per_s'] / one['steps_per_s']:.1f}x the aggregate throughput.",
    ]


def _study_lines(rows: list[dict], studies: list[dict] | None) -> list[str]:
    """Each finished sweep's measured time, beside this benchmark's projection of it."""
    lines = []
    for st in studies or []:
        row = next(
            (r for r in rows if r["runs"] == st["runs_at_once"] and r.get("precision", "f32") == st["precision"]), None
        )
        text = (
            f"Measured: `{st['dir']}` ({st['sweep']}, {st['runs']} runs x {st['iterations']} iterations, "
            f"{st['precision']}, {st['runs_at_once']} at once on {st['devices']} devices): "
            f"**{st['wall_s'] / 60:.1f} min**, the median chunk {st['median_s_per_iteration']:.3f} s per iteration"
        )
        if row:
            groups = -(-st["runs"] // st["runs_at_once"])
            proj = row["compile_s"] + groups * st["iterations"] * row["s_per_iteration"]
            text += (
                f"; this benchmark projects {proj / 60:.1f} min ({groups} x {st['iterations']} x "
                f"{row['s_per_iteration']:.3f} s + compile; the sweep also checkpoints every chunk)"
            )
        lines += ["", text + "."]
    return lines


def _grouping_lines(grouping: dict | None) -> list[str]:
    """The study's 150 runs in groups of each size: every round, the median, the speed."""
    if not grouping:
        return []
    med = {int(g): statistics.median(v) for g, v in grouping.items()}
    default = parallel.default_runs_at_once(STUDY_RUNS)
    base = med.get(STUDY_RUNS)
    rounds = len(next(iter(grouping.values())))
    lines = [
        "",
        f"## Grouping the study's {STUDY_RUNS} runs (f32, {rounds} interleaved rounds)",
        "",
        f"| runs at once | host devices | s per iteration of all {STUDY_RUNS} (each round) | median | "
        "speed vs all at once |",
        "|---|---|---|---|---|",
    ]
    for g, values in grouping.items():
        g = int(g)
        mark = " (default here)" if g == default else ""
        lines.append(
            f"| {g} x {STUDY_RUNS // g}{mark} | {parallel.default_host_devices(g)} | "
            + ", ".join(f"{v:.3f}" for v in values)
            + f" | {med[g]:.3f} | "
            + (f"{base / med[g]:.2f}x" if base else "-")
            + " |"
        )
    return lines


def _lever_lines(levers: dict) -> list[str]:
    """The XLA CPU levers at 150 runs, each against the first (paired, where measured in rounds)."""
    if not levers:
        return []
    first = levers[next(iter(levers))]
    base = first["s_per_iteration"]
    lines = [
        "",
        f"## XLA CPU levers, {STUDY_RUNS} runs, side by side",
        "",
        "| setting | s per iteration | speed-up vs the first row |",
        "|---|---|---|",
    ]
    for key, r in levers.items():
        paired = _ratio(r, first, invert=True)
        cell = _ratio_cell(paired) if paired and r is not first else f"{base / r['s_per_iteration']:.2f}x"
        lines.append(f"| {_lever_label(key)} | {_s(r)} | {cell} |")
    return lines


def _layout_lines(levers: dict) -> list[str]:
    """The fastest of the layout rows (what ``--layout auto`` would choose here), and the
    default (three per core, per-device) against it."""
    rows = {k: levers[k] for k in LAYOUT_LEVERS if k in levers}
    if len(rows) < 2 or "three_per_core" not in rows:
        return []
    f32 = {k: r for k, r in rows.items() if k != "three_per_core_bf16"}
    best = min(f32, key=lambda k: f32[k]["s_per_iteration"])
    default = rows["three_per_core"]
    lines = [
        "",
        "## The layout chosen by measurement",
        "",
        f"Least median of the f32 layouts here: **{_lever_label(best)}** ({_s(f32[best])} s per iteration).",
    ]
    paired = _ratio(default, f32[best])
    if best == "three_per_core":
        lines.append(
            "The default (three per core, per-device program) is the fastest layout; `--layout auto` keeps it."
        )
    elif paired:
        beat = all(d > b for d, b in zip(default["rounds"], f32[best]["rounds"]))
        lines.append(
            f"The default (three per core, per-device) takes {_ratio_cell(paired)} its time"
            + (
                ": within 5 % of it"
                if paired["high"] <= 1.05
                else ("" if not bench_stats.distinguishable(paired) else ": more than 5 % slower")
            )
            + ". "
            + (
                "It beat the default in every round: `--layout auto` (aero_jax.sweep.layout's rule) would choose it."
                if beat
                else "It did not beat the default in every round: `--layout auto` "
                "(aero_jax.sweep.layout's rule) keeps the default and its numbers."
            )
        )
    if "three_per_core_bf16" in rows:
        pb = _ratio(rows["three_per_core_bf16"], default)
        if pb:
            lines.append(
                f"bf16 hidden dots at three per core take {_ratio_cell(pb)} the f32 time (they change the "
                "numbers: `--layout auto:bf16` lets them compete)."
            )
    return lines


def _component_lines(parts: dict | None) -> list[str]:
    """One iteration split into rollout, update and evaluation, per precision."""
    if not parts:
        return []
    first = next(iter(parts.values()))
    names = list(parts)
    lines = [
        "",
        f"## One iteration at {first['runs']} runs, by part (each jitted alone)",
        "",
        "| part | " + " | ".join(f"{p} [s]" for p in names) + " | " + " | ".join(f"{p} share" for p in names) + " |",
        "|---|" + "---|" * (2 * len(names)),
    ]
    totals = {p: v["rollout_s"] + v["update_s"] + v["evaluation_s_per_iteration"] for p, v in parts.items()}
    for name, key in [
        ("rollout (2,048 steps)", "rollout_s"),
        ("update (10 epochs x 32 minibatches)", "update_s"),
        ("evaluation (800 steps, every 4.9 iterations)", "evaluation_s_per_iteration"),
    ]:
        lines.append(
            f"| {name} | "
            + " | ".join(f"{parts[p][key]:.3f}" for p in names)
            + " | "
            + " | ".join(f"{parts[p][key] / totals[p]:.0%}" for p in names)
            + " |"
        )
    return lines


def _kernel_lines(kernels: dict | None) -> list[str]:
    """The code-level levers before and after, the update's dots' rates and their floor."""
    if not kernels:
        return []
    from aero_jax.tools.bench_parts import dot_floor_minutes

    k = kernels
    lines = [
        "",
        f"## Code-level levers and the update's dots ({k['runs']} runs on one single-threaded device, "
        "the per-device share of 150 runs)",
        "",
        "| kernel | before | after | speed-up |",
        "|---|---|---|---|",
        f"| epoch permutation of 2,048 (`jax.random.permutation` -> `permutation.permutation`) | "
        f"{k['permutation_jax_ms']:.1f} ms | {k['permutation_aero_jax_ms']:.1f} ms | "
        f"{k['permutation_jax_ms'] / k['permutation_aero_jax_ms']:.1f}x |",
        f"| 64 x 64 layer, forward + weight gradient (autodiff -> `networks.dense`) | "
        f"{k['hidden_layer_grad_autodiff_us']:.0f} us | {k['hidden_layer_grad_custom_vjp_us']:.0f} us | "
        f"{k['hidden_layer_grad_autodiff_us'] / k['hidden_layer_grad_custom_vjp_us']:.2f}x |",
    ]
    if "hidden_layer_grad_bf16_us" in k:
        lines.append(
            f"| 64 x 64 layer, forward + weight gradient (`networks.dense` -> `networks.dense_bf16`) | "
            f"{k['hidden_layer_grad_custom_vjp_us']:.0f} us | {k['hidden_layer_grad_bf16_us']:.0f} us | "
            f"{k['hidden_layer_grad_custom_vjp_us'] / k['hidden_layer_grad_bf16_us']:.2f}x |"
        )
    lines += ["", "| batched dot [runs, 64, 64] x [runs, 64, 64] | GFLOPS on one core |", "|---|---|"]
    rates = {name.removeprefix("gflops "): v for name, v in k.items() if name.startswith("gflops ")}
    lines += [f"| {name} | {v:.1f} |" for name, v in rates.items()]
    best = max(v for name, v in rates.items() if "bf16" not in name)
    lines += [
        "",
        f"The update's 64 x 64 dots alone (6 per run and minibatch: forward, input and weight "
        f"gradient of the actor's and the critic's hidden layer) take "
        f"**{dot_floor_minutes(best, CORES):.1f} min** of the full study at the best f32 rate above on "
        f"all {CORES} cores.",
    ]
    return lines + _update_op_lines(k.get("update_ops"), best)


def _update_op_lines(ops: dict | None, best_gflops: float) -> list[str]:
    """:func:`bench_parts.update_op_profile`: the update's op time by kind, and the rate its
    matmuls reach inside the program against ``best_gflops`` alone."""
    if not ops:
        return []
    total = sum(ops["ms"].values())
    lines = [
        "",
        f"## Where the update's time goes ({ops['runs']} runs on one single-threaded device, XLA's profiler)",
        "",
        "| op kind | ms per update (10 x 32 minibatches) | share of the ops' time |",
        "|---|---|---|",
    ]
    lines += [f"| {kind} | {ms:.1f} | {ms / total:.0%} |" for kind, ms in ops["ms"].items()]
    rest = ops["wall_ms"] - total
    if rest > 0:
        lines.append(f"| in no op (the runtime's dispatch and loops: the wall minus the ops' sum) | {rest:.1f} | - |")
    lines += [
        "",
        f"Inside the update the matmuls run at **{ops['matmul_gflops']:.1f} GFLOPS** "
        f"(`bench_parts.update_matmul_flop` per run and minibatch), against {best_gflops:.1f} for the "
        "batched 64 x 64 dot alone above; an op's time is summed over the threads that ran it, "
        "and the wall time was taken with the profiler on.",
    ]
    return lines


def _plot(rows: list[dict], rejax: dict, sb3: float | None, path: Path) -> None:
    """``scaling.png``: aggregate env-steps/s against parallel runs, per precision, with the peers."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for prec in dict.fromkeys(r.get("precision", "f32") for r in rows):
        rs = [r for r in rows if r.get("precision", "f32") == prec]
        ax.plot([r["runs"] for r in rs], [r["steps_per_s"] for r in rs], "o-", label=f"aero_jax ({prec})")
    if rejax:
        ns = sorted(rejax)
        ax.plot(ns, [rejax[n]["steps_per_s"] for n in ns], "s--", label="rejax PPO (vmap)")
    if sb3:
        ax.axhline(sb3, color="gray", ls=":", label="SB3 PPO, one process")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("parallel runs in one program")
    ax.set_ylabel("aggregate env-steps/s (with updates)")
    ax.set_title(provenance.machine()[:60], fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=120)


def _ordered(d: dict | None, order: list[str]) -> dict | None:
    """``d`` with the keys of ``order`` first, in that order (the rest after, as they come)."""
    if d is None:
        return None
    rank = {k: i for i, k in enumerate(order)}
    return dict(sorted(d.items(), key=lambda kv: rank.get(str(kv[0]), len(rank))))


def _saved_levers(levers: dict | None) -> dict:
    """A ``bench.json``'s levers (keyed by description) keyed by :data:`LEVERS`' ids again, in
    their order; a description no lever has any more stays as it is, after them."""
    by_description = {lv.description: key for key, lv in LEVERS.items()}
    return _ordered({by_description.get(name, name): r for name, r in (levers or {}).items()}, list(LEVERS))


def rerender(path: Path, out: Path) -> int:
    """``--rerender``: the report of a saved ``bench.json`` by the current report code, with its
    own command line and machine (the machine line is this one's: run it where it was measured)."""
    try:
        saved = read_json(path, "a bench.json")
        rows = saved["rows"]
    except (FileFormatError, KeyError, TypeError) as err:
        print(f"error: --rerender {path}: not a readable bench.json ({err})", file=sys.stderr)
        return 2
    if saved.get("machine") != provenance.machine():
        print(
            f"error: --rerender {path}: measured on {saved.get('machine')!r}, this is {provenance.machine()!r}",
            file=sys.stderr,
        )
        return 2
    print(
        write_report(
            rows,
            _saved_levers(saved.get("levers")),
            saved.get("sb3_steps_per_s"),
            out,
            _ordered(saved.get("components"), list(PRECISIONS)),
            _ordered(saved.get("kernels"), KERNEL_ORDER),
            saved.get("rejax"),
            saved.get("studies"),
            _ordered(saved.get("grouping"), [str(g) for g in GROUPINGS]),
            saved.get("command") or [],
            saved.get("peers"),
            saved.get("load"),
        )
    )
    return 0
