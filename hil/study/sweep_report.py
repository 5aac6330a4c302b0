"""A sweep's ``summary.md`` and figures (``figures/*.png``), from its assembled results.

- ``mean_error_vs_time.png``: the mean horizontal error against time, one line per case (the
  first 20 cases if there are more);
- ``final_error_by_case.png``: the mean final horizontal error of every case, with the spread
  (1-sigma over realisations);
- for every swept axis with at least two numeric values, ``final_error_vs_<axis>.png``: the mean
  final error against the axis, one line per value of another swept axis (the one with the fewest
  values), averaged over any remaining axes.

Errors in m, times in min in the figures and s in the tables.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from hil.study import sweep as sweep_mod

MAX_LINES = 20


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _case_stats(sweep, rows, curves) -> list[dict]:
    stats = []
    ci = rows["case_index"]
    for i, sc in enumerate(sweep.cases):
        sel = ci == i
        t_s, mean, std = curves[i]
        stats.append({"name": sc.name, "label": sc.label, "final_mean": float(mean[-1]),
                      "final_std": float(std[-1]), "max_mean": float(mean.max()),
                      "mean_of_max": float(rows["max_error_m"][sel].mean()), "n": int(sel.sum()),
                      "params": {k: sweep_mod.value_of(sc, k) for k in sweep.swept}})
    _add_bound_ratios(stats)
    return stats


BOUND_KEY = "navigator.calibration"


def _add_bound_ratios(stats: list[dict]) -> None:
    """Where the calibration is swept and ``bound`` is among its values (the filter told each
    realisation's true errors: :mod:`hil.estimator`), each case's final and largest mean error as a
    ratio to the bound case with the same other parameters (``final_ratio``, ``max_ratio``)."""
    def others(s):
        return tuple(sorted((k, repr(v)) for k, v in s["params"].items() if k != BOUND_KEY))
    bounds = {others(s): s for s in stats if s["params"].get(BOUND_KEY) == "bound"}
    for s in stats:
        b = bounds.get(others(s)) if BOUND_KEY in s["params"] else None
        if b is not None and b["final_mean"] > 0 and b["max_mean"] > 0:
            s["final_ratio"], s["max_ratio"] = s["final_mean"] / b["final_mean"], s["max_mean"] / b["max_mean"]


def _axes(sweep) -> dict:
    """Swept keys with their distinct values in order of appearance (grid axes first)."""
    axes = {k: list(v) for k, v in sweep.axes.items()}
    for k in sweep.swept:
        if k not in axes:
            vals = []
            for sc in sweep.cases:
                v = sweep_mod.value_of(sc, k)
                if v not in vals:
                    vals.append(v)
            axes[k] = vals
    return axes


def figures(out: Path, sweep, stats, curves) -> list[str]:
    """Write the figures into ``out / "figures"``; returns their paths relative to ``out``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fdir = out / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(8, 5))
    for i, s in enumerate(stats[:MAX_LINES]):
        t_s, mean, _ = curves[i]
        ax.plot(t_s / 60.0, mean, lw=1.2, label=s["label"] or s["name"])
    ax.set_xlabel("time (min)")
    ax.set_ylabel("mean horizontal error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    ax.set_title(f"{sweep.name}: mean horizontal error, {sweep.realisations} realisations")
    fig.tight_layout()
    fig.savefig(fdir / "mean_error_vs_time.png", dpi=100)
    plt.close(fig)
    written.append("figures/mean_error_vs_time.png")
    fig, ax = plt.subplots(figsize=(8, max(3.0, 0.25 * len(stats) + 1)))
    y = np.arange(len(stats))
    ax.barh(y, [s["final_mean"] for s in stats], xerr=[s["final_std"] for s in stats], color="tab:blue", alpha=0.7)
    ax.set_yticks(y, [s["name"] for s in stats], fontsize=6)
    ax.invert_yaxis()
    ax.set_xlabel("final horizontal error (m): mean and 1-sigma over realisations")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(fdir / "final_error_by_case.png", dpi=100)
    plt.close(fig)
    written.append("figures/final_error_by_case.png")
    axes = _axes(sweep)
    for key, vals in axes.items():
        if len(vals) < 2 or not all(isinstance(v, float) for v in vals):
            continue
        others = [k for k, v in axes.items() if k != key and 2 <= len(v) <= 8]
        other = min(others, key=lambda k: len(axes[k])) if others else None
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for ov in (axes[other] if other else [None]):
            xs, ys = [], []
            for v in vals:
                sel = [s["final_mean"] for s in stats if s["params"][key] == v
                       and (other is None or s["params"][other] == ov)]
                if sel:
                    xs.append(v)
                    ys.append(float(np.mean(sel)))
            if xs:
                ax.plot(xs, ys, "o-", label=f"{other} = {_fmt(ov)}" if other else None)
        ax.set_xlabel(key)
        ax.set_ylabel("mean final horizontal error (m)")
        ax.grid(alpha=0.3)
        if other:
            ax.legend(fontsize=7)
        ax.set_title(f"final error against {key}")
        fig.tight_layout()
        name = "figures/final_error_vs_" + re.sub(r"[^A-Za-z0-9_.-]", "_", key) + ".png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        written.append(name)
    return written


def summary_md(sweep, stats, figs: list[str]) -> str:
    """The summary.md text: the sweep, a table of every case, a pivot of two grid axes, the figures."""
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description, ""]
    lines += [f"- file: `{sweep.source}`; {len(sweep.cases)} cases x {sweep.realisations} realisations, "
              f"seed {sweep.seed} (a realisation's result depends only on its case and seed)",
              "- tables: `results.parquet` (one row per case x realisation), `curves.parquet` "
              "(mean and std of the horizontal error against time per case)", "",
              "## Cases", ""]
    keys = list(sweep.swept)
    ratios = any("final_ratio" in s for s in stats)
    head = ["case", *keys, "final mean error (m)", "std (m)", "largest mean error (m)", "mean of largest (m)"]
    head += ["final / bound", "largest / bound"] if ratios else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in stats:
        cells = [s["name"], *(_fmt(s["params"][k]) for k in keys), f"{s['final_mean']:.1f}", f"{s['final_std']:.1f}",
                 f"{s['max_mean']:.1f}", f"{s['mean_of_max']:.1f}"]
        if ratios:
            cells += [f"{s['final_ratio']:.3f}", f"{s['max_ratio']:.3f}"] if "final_ratio" in s else ["", ""]
        lines.append("| " + " | ".join(cells) + " |")
    grid = [k for k, v in sweep.axes.items() if len(v) >= 2]
    if len(grid) >= 2:
        a, b = grid[0], grid[1]
        lines += ["", f"## Mean final error (m): {a} (rows) x {b} (columns)", "",
                  "| " + " | ".join([a, *(_fmt(v) for v in sweep.axes[b])]) + " |",
                  "|" + "---|" * (len(sweep.axes[b]) + 1)]
        for va in sweep.axes[a]:
            cells = []
            for vb in sweep.axes[b]:
                sel = [s["final_mean"] for s in stats if s["params"][a] == va and s["params"][b] == vb]
                cells.append(f"{np.mean(sel):.1f}" if sel else "")
            lines.append("| " + " | ".join([_fmt(va), *cells]) + " |")
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figs]
    return "\n".join(lines) + "\n"


def write(out: Path, sweep, rows, curves) -> list[str]:
    """Write summary.md and the figures; returns the file names relative to ``out``."""
    stats = _case_stats(sweep, rows, curves)
    figs = figures(out, sweep, stats, curves)
    (out / "summary.md").write_text(summary_md(sweep, stats, figs))
    return ["summary.md", *figs]
