"""The files of a robustness map (:mod:`aero_jax.analysis.robustness_map`): arrays, tables, heatmaps.

Per plant of the grid, the statistics over an arm's seeds are the median deviation on the 80 s
profile, the median of each seed's mean deviation over the random profiles, and the fraction of
seeds under the paper's 4 deg. The table gives per arm the nominal plant's figures and, over the
grid, the median and the worst plant of the per-plant medians and the share of plants where at
least half the seeds stay under 4 deg.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from aero_jax.analysis.robustness_grid import Axis, MapResult
from aero_jax.store import file_names, files
from aero_jax.task.evaluation import THRESHOLD_DEG

_COLUMNS = (
    "arm",
    "seeds (n)",
    "nominal deviation (deg)",
    "nominal random profiles (deg)",
    "nominal voltage (V)",
    "grid median deviation (deg)",
    "worst plant deviation (deg)",
    "worst plant",
    "plants with half the seeds < 4 deg",
    "grid median voltage (V)",
)


def _arm_rows(result) -> list[dict]:
    """One row per arm (floats; the worst plant as ``field=value`` text): every deviation and
    voltage a median over the arm's ``n`` seeds' final policies (``seeds (n)``)."""
    rows = []
    for i, arm in enumerate(result.arms):
        med = np.median(result.deviation[i], axis=0)  # [N_1, (N_2)]
        ok = np.mean(result.deviation[i] < THRESHOLD_DEG, axis=0) >= 0.5
        worst = np.unravel_index(int(np.argmax(med)), med.shape)
        where = ", ".join(f"{a.field}{'x' if a.factor else '='}{a.values[j]:.3g}" for a, j in zip(result.axes, worst))
        rows.append(
            {
                "arm": arm,
                "seeds (n)": int(result.seeds),
                "nominal deviation (deg)": float(np.median(result.nominal_deviation[i])),
                "nominal random profiles (deg)": float(np.median(result.nominal_random_deviation[i])),
                "nominal voltage (V)": float(np.median(result.nominal_voltage[i])),
                "grid median deviation (deg)": float(np.median(med)),
                "worst plant deviation (deg)": float(med[worst]),
                "worst plant": where,
                "plants with half the seeds < 4 deg": float(ok.mean()),
                "grid median voltage (V)": float(np.median(np.median(result.voltage[i], axis=0))),
            }
        )
    return rows


def table_markdown(result) -> str:
    head = (
        "| arm | n | nominal ° | nominal, random profiles ° | nominal V | grid median ° | worst plant ° "
        "| worst plant | plants ≤ 4° (half the seeds) | grid median V |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|"]
    for r in _arm_rows(result):
        lines.append(
            f"| {_md(r['arm'])} | {r['seeds (n)']} | {r['nominal deviation (deg)']:.2f} | "
            f"{r['nominal random profiles (deg)']:.2f} | "
            f"{r['nominal voltage (V)']:.2f} | {r['grid median deviation (deg)']:.2f} | "
            f"{r['worst plant deviation (deg)']:.2f} | {_md(r['worst plant'])} | "
            f"{100 * r['plants with half the seeds < 4 deg']:.0f}% | {r['grid median voltage (V)']:.2f} |"
        )
    grid = " x ".join(f"{a.label} {a.values[0]:g}-{a.values[-1]:g} ({len(a.values)})" for a in result.axes)
    return (
        f"Every number is of the final policies of n = {result.seeds} seeds per arm: per plant their median "
        f"(the share: of plants where at least half of them stay under {THRESHOLD_DEG:g}°); over the grid, the "
        f"median and the worst of those per-plant medians. Grid {grid}; the 80 s profile unless said.\n\n"
        + "\n".join(lines)
        + "\n"
    )


def _md(text: str) -> str:
    """A markdown table cell: an arm's ``|`` (``baseline+norm|dead_zone=1V``) escaped, or the row
    gets a column more."""
    return str(text).replace("|", "\\|")


def _table_csv(result) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in _arm_rows(result):
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def arrays(result) -> dict:
    """Everything of the map for ``robustness_map.npz``."""
    out = {
        "arms": np.asarray(result.arms),
        "seeds": np.arange(result.seeds),
        "fields": np.asarray([a.field for a in result.axes]),
        "factor": np.asarray([a.factor for a in result.axes]),
        "deviation": result.deviation,
        "voltage": result.voltage,
        "crashed": result.crashed,
        "random_deviation": result.random_deviation,
        "nominal_deviation": result.nominal_deviation,
        "nominal_voltage": result.nominal_voltage,
        "nominal_random_deviation": result.nominal_random_deviation,
        "nominal_point": result.nominal_point,
    }
    for k, a in enumerate(result.axes):
        out[f"axis{k}_values"] = a.values
    return out


def _panels(result, i: int):
    """The three per-plant statistics of arm ``i``: (title, array, kind), each named for what it
    is: a median (or a fraction) over the arm's ``n`` seeds' final policies."""
    n = result.seeds
    return (
        (
            f"median over n = {n} seeds' final policies:\ndeviation on the 80 s profile (°)",
            np.median(result.deviation[i], axis=0),
            "deg",
        ),
        (
            f"median over n = {n} seeds' final policies:\nmean deviation on the random profiles (°)",
            np.median(result.random_deviation[i], axis=0),
            "deg",
        ),
        (
            f"fraction of the n = {n} seeds' final policies\nunder {THRESHOLD_DEG:g}° on the 80 s profile",
            np.mean(result.deviation[i] < THRESHOLD_DEG, axis=0),
            "frac",
        ),
    )


def plot_map(result, path, arms: list[int] | None = None) -> None:
    """Heatmaps (two axes) or curves (one axis) of the arms ``arms`` (all by default), a row each,
    the arm's name on the row; the title names only the marks the panels carry."""
    plt = files.pyplot()
    from matplotlib.patches import Rectangle

    arms = list(range(len(result.arms))) if arms is None else arms
    two = len(result.axes) == 2
    fig, axs = plt.subplots(len(arms), 3, figsize=(14, 3.8 * len(arms)), squeeze=False)
    marks = {"nominal": False, "range": False, "contour": False}
    x = result.axes[-1]
    for row, i in enumerate(arms):
        box = result.ranges.get(result.arms[i], {})
        for col, (title, data, kind) in enumerate(_panels(result, i)):
            ax = axs[row, col]
            deg = kind == "deg"
            if two:
                y = result.axes[0]
                # Deviations on a linear 0-2x threshold scale (darker is worse, beyond saturates),
                # with the 4 deg contour: the question is which plants a policy still holds.
                im = ax.imshow(
                    data,
                    origin="lower",
                    aspect="auto",
                    extent=_extent(x.values) + _extent(y.values),
                    cmap="magma_r" if deg else "RdYlGn",
                    vmin=0.0,
                    vmax=2 * THRESHOLD_DEG if deg else 1.0,
                )
                fig.colorbar(im, ax=ax, extend="max" if deg else "neither")
                if deg and np.nanmin(data) < THRESHOLD_DEG < np.nanmax(data) and min(data.shape) > 1:
                    ax.contour(x.values, y.values, data, levels=[THRESHOLD_DEG], colors="white", linewidths=1.2)
                    marks["contour"] = True
                ax.plot(*result.nominal_point[i][::-1], marker="+", color="red", markersize=12, mew=2)
                marks["nominal"] = True
                if y.field in box or x.field in box:
                    (x0, x1), (y0, y1) = (_span(box, a, result.nominal_point[i][k]) for k, a in ((1, x), (0, y)))
                    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="red", ls="--", lw=1.5))
                    marks["range"] = True
                _limit(ax.set_ylim, y.values)  # the grid's own span, not half a cell beyond it
                ax.set_ylabel(y.label)
            else:
                ax.plot(x.values, data, marker="o")
                if deg:  # linear from 0: a log scale of a narrow span gave ticks like 4x10^0
                    top = np.nanmax(data) if np.isfinite(data).any() else THRESHOLD_DEG
                    ax.set_ylim(0.0, 1.1 * max(float(top), THRESHOLD_DEG))
                    ax.axhline(THRESHOLD_DEG, color="grey", ls=":")
                    ax.set_ylabel("°")
                else:
                    ax.set_ylim(-0.05, 1.05)  # a fraction, also when it is 0 everywhere
                    ax.set_ylabel("fraction of seeds")
                ax.axvline(result.nominal_point[i][0], color="red", ls="-", lw=1)
                marks["nominal"] = True
                if x.field in box:
                    ax.axvspan(*box[x.field], color="red", alpha=0.1)
                    marks["range"] = True
            _limit(ax.set_xlim, x.values)
            ax.set_xlabel(x.label)
            ax.set_title(title, fontsize=9)
        axs[row, 0].annotate(
            result.arms[i],
            xy=(0, 0.5),
            xycoords="axes fraction",
            xytext=(-58, 0),
            textcoords="offset points",
            rotation=90,
            ha="right",
            va="center",
            fontsize=10,
            fontweight="bold",
        )
    if two:
        legend = (
            ["+: nominal plant"]
            + (["red dashes: training ranges"] if marks["range"] else [])
            + ([f"white: {THRESHOLD_DEG:g}° contour"] if marks["contour"] else [])
        )
    else:
        legend = (
            ["red line: nominal plant"]
            + (["red band: training range"] if marks["range"] else [])
            + [f"dotted: {THRESHOLD_DEG:g}°"]
        )
    fig.suptitle(f"Final policies on plants they were not trained on ({'; '.join(legend)})", fontsize=10)
    fig.tight_layout()
    files.atomic_save_figure(fig, path)
    plt.close(fig)


def _limit(set_lim, values: np.ndarray) -> None:
    if len(values) > 1:
        set_lim(float(values[0]), float(values[-1]))


def _extent(values: np.ndarray) -> list[float]:
    """imshow's extent of cells centred on evenly spaced ``values``."""
    step = (values[-1] - values[0]) / (len(values) - 1) if len(values) > 1 else 1.0
    return [float(values[0] - step / 2), float(values[-1] + step / 2)]


def _span(box: dict, axis, nominal: float) -> tuple[float, float]:
    """The training range of ``axis``'s field in the grid's coordinates (the nominal if fixed)."""
    return tuple(box[axis.field]) if axis.field in box else (nominal, nominal)


def write_views(result, out: Path) -> None:
    """``table.md``, ``table.csv``, ``map.png`` and ``ARM.png`` under ``out`` (atomic)."""
    files.atomic_write_text(out / "table.md", table_markdown(result))
    files.atomic_write_text(out / "table.csv", _table_csv(result))
    plot_map(result, out / "map.png")
    for i, arm in enumerate(result.arms):
        plot_map(result, out / f"{file_names.file_name(arm)}.png", arms=[i])


def load(out: Path):
    """The :class:`~aero_jax.analysis.robustness_grid.MapResult` a map directory holds (its npz and
    manifest), for :func:`write_views` again; ``ValueError`` naming the file if unreadable."""
    try:
        manifest = files.read_json(out / "manifest.json", "the map's manifest")
        with np.load(out / "robustness_map.npz") as z:
            a = {k: z[k] for k in z.files}
        axes = [
            Axis(str(f), a[f"axis{k}_values"], bool(fac)) for k, (f, fac) in enumerate(zip(a["fields"], a["factor"]))
        ]
        return MapResult(
            arms=[str(x) for x in a["arms"]],
            seeds=len(a["seeds"]),
            axes=axes,
            deviation=a["deviation"],
            voltage=a["voltage"],
            crashed=a["crashed"],
            random_deviation=a["random_deviation"],
            nominal_deviation=a["nominal_deviation"],
            nominal_voltage=a["nominal_voltage"],
            nominal_random_deviation=a["nominal_random_deviation"],
            ranges=manifest["training_ranges"],
            nominal_point=a["nominal_point"],
            wall_s=float(manifest["wall_s"]),
        )
    except (OSError, KeyError, TypeError, files.FileFormatError) as err:
        raise ValueError(f"{out}: not a robustness map ({type(err).__name__}: {err})") from None


def write(result, out: Path, study: Path, argv: list[str], record: dict) -> None:
    """``robustness_map.npz``, the views (:func:`write_views`) and ``manifest.json`` (last)
    under ``out``, each written atomically."""
    files.atomic_savez(out / "robustness_map.npz", **arrays(result))
    write_views(result, out)
    files.atomic_write_json(
        out / "manifest.json",
        {
            "command": "python -m aero_jax.analysis.robustness_map " + " ".join(argv),
            "study": str(study),
            "arms": result.arms,
            "seeds": result.seeds,
            "axes": [
                {"field": a.field, "factor": a.factor, "values": [float(v) for v in a.values]} for a in result.axes
            ],
            "training_ranges": result.ranges,
            "wall_s": round(result.wall_s, 1),
            "plants": math.prod(len(a.values) for a in result.axes),
            **record,
        },
    )
