"""sweep.png: where the robot passes and where it stops (matplotlib, headless, imported only here).

First panel: the pass/fail map over the first two axes (each cell the share of its runs that
passed, over the other axes and the seeds; a sampled axis with many values is a scatter instead).
Then one panel per axis: the chosen figure (e.g. `worst.twist_error`) of every run over that axis,
passed green, failed red, with the median per value. The axes are the spec's, then robot,
scenario and seed where they vary (the regression matrix: robot x scenario).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from holocart.sim.sweep.results import figure_of

PASS, FAIL, ERROR = "#4caf50", "#e53935", "#9e9e9e"
#: an axis with more distinct values than this is drawn as a scatter on the map, not as cells
MAX_CELLS = 40


class PlotAxis:
    """One axis of the plots: its name, how to read its value from a record, how to draw it."""

    def __init__(self, name: str, implicit: bool = False, log: bool | None = None, categorical: bool = False):
        self.name = name
        self.implicit = implicit
        self.log = log                  # None: decide from the values
        self.categorical = categorical

    def __call__(self, rec: dict):
        return rec.get(self.name) if self.implicit else (rec.get("params") or {}).get(self.name)


def plot_axes(spec_axes: dict, records: list[dict]) -> list[PlotAxis]:
    """The axes of the plots: the spec's (a log range on a log scale), then robot, scenario and
    seed where the records differ in them (drawn as categories)."""
    out = [PlotAxis(a, log=True if getattr(ax, "scale", None) == "log" or getattr(ax, "random", None) == "loguniform"
                    else None) for a, ax in spec_axes.items()]
    for name in ("robot", "scenario", "seed"):
        if len({json.dumps(r.get(name)) for r in records}) > 1:
            out.append(PlotAxis(name, implicit=True, log=False, categorical=True))
    return out


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _levels(values: list) -> list:
    """Distinct values of an axis in display order: numbers sorted, anything else as first met."""
    seen: dict[str, object] = {}
    for v in values:
        seen.setdefault(json.dumps(v, sort_keys=True), v)
    levels = list(seen.values())
    if levels and all(_is_num(v) for v in levels):
        levels.sort()
    return levels


def _label(v) -> str:
    if v is None:
        return ""
    if _is_num(v):
        return f"{v:.4g}"
    if isinstance(v, str):
        return v
    return json.dumps(v)


def _log_scale(levels: list, axis: "PlotAxis | None" = None) -> bool:
    if axis is not None and axis.log is not None:
        return axis.log
    return len(levels) > 2 and all(_is_num(v) and v > 0 for v in levels) and max(levels) / min(levels) >= 20


def _numeric(levels: list, axis: "PlotAxis") -> bool:
    return not axis.categorical and bool(levels) and all(_is_num(v) for v in levels)


def _map_panel(ax, fig, fx: PlotAxis, fy: PlotAxis, records) -> None:
    import numpy as np
    from matplotlib.colors import LinearSegmentedColormap

    cmap = LinearSegmentedColormap.from_list("passed", [FAIL, "#ffb300", PASS])
    xs = _levels([fx(r) for r in records])
    ys = _levels([fy(r) for r in records])
    judged = [r for r in records if r["status"] in ("pass", "fail")]
    if len(xs) > MAX_CELLS or len(ys) > MAX_CELLS:   # sampled axes: one dot per run
        for status, colour, marker in (("pass", PASS, "o"), ("fail", FAIL, "x")):
            pts = [(fx(r), fy(r)) for r in judged if r["status"] == status]
            if pts:
                ax.scatter(*zip(*pts), c=colour, marker=marker, s=18, label=f"{status}ed ({len(pts)})")
        if _numeric(xs, fx) and _log_scale(xs, fx):
            ax.set_xscale("log")
        if _numeric(ys, fy) and _log_scale(ys, fy):
            ax.set_yscale("log")
        ax.legend(loc="best", fontsize=8)
    else:
        key = lambda v: json.dumps(v, sort_keys=True)  # noqa: E731
        ix = {key(v): i for i, v in enumerate(xs)}
        iy = {key(v): i for i, v in enumerate(ys)}
        passed = np.zeros((len(ys), len(xs)))
        judged_n = np.zeros((len(ys), len(xs)))
        total = np.zeros((len(ys), len(xs)))
        for r in records:
            i, j = iy[key(fy(r))], ix[key(fx(r))]
            total[i, j] += 1
            if r["status"] in ("pass", "fail"):
                judged_n[i, j] += 1
                passed[i, j] += r["status"] == "pass"
        share = np.where(judged_n > 0, passed / np.maximum(judged_n, 1), np.nan)
        ax.set_facecolor(ERROR)   # cells whose every run erred
        im = ax.imshow(share, cmap=cmap, vmin=0.0, vmax=1.0, origin="lower", aspect="auto",
                       interpolation="nearest")
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        cb.set_label("share of runs that passed")
        if len(xs) * len(ys) <= 400:
            for i in range(len(ys)):
                for j in range(len(xs)):
                    if total[i, j]:
                        text = f"{int(passed[i, j])}/{int(total[i, j])}"
                        ax.text(j, i, text, ha="center", va="center", fontsize=7 if len(xs) > 10 else 8,
                                color="black")
        ax.set_xticks(range(len(xs)), [_label(v) for v in xs], rotation=45 if len(xs) > 6 else 0,
                      ha="right" if len(xs) > 6 else "center", fontsize=8)
        ax.set_yticks(range(len(ys)), [_label(v) for v in ys], fontsize=8)
    ax.set_xlabel(fx.name)
    ax.set_ylabel(fy.name)
    ax.set_title(f"runs passed: {fx.name} x {fy.name}" if fy.name else f"runs passed over {fx.name}")


def _figure_panel(ax, f: PlotAxis, figure, records) -> None:
    import numpy as np

    levels = _levels([f(r) for r in records])
    numeric = _numeric(levels, f)
    name = f.name
    key = lambda v: json.dumps(v, sort_keys=True)  # noqa: E731
    pos = {key(v): (v if numeric else i) for i, v in enumerate(levels)}
    groups: dict[str, list[dict]] = {}
    for r in records:
        groups.setdefault(key(f(r)), []).append(r)
    shown = 0
    for status, colour, marker in (("pass", PASS, "o"), ("fail", FAIL, "x"), ("error", ERROR, "s")):
        xs, ys = [], []
        for k, rs in groups.items():
            with_fig = [r for r in rs if figure_of(r, figure) is not None]
            for n, r in enumerate(with_fig):
                if r["status"] != status:
                    continue
                x = pos[k]
                if not numeric and len(with_fig) > 1:   # spread a category's runs a little
                    x = x + 0.5 * (n / (len(with_fig) - 1) - 0.5)
                xs.append(x)
                ys.append(figure_of(r, figure))
        if xs:
            ax.scatter(xs, ys, c=colour, marker=marker, s=16, alpha=0.8, label=f"{status} ({len(xs)})")
            shown += len(xs)
    med_x, med_y = [], []
    for v in levels:
        vals = [f for f in (figure_of(r, figure) for r in groups[key(v)]) if f is not None]
        if vals:
            med_x.append(pos[key(v)])
            med_y.append(float(np.median(vals)))
    if med_x:   # a line between the values of a numeric axis, a bar at each category
        ax.plot(med_x, med_y, color="black", lw=1.2 if numeric else 0, marker="_", ms=10 if numeric else 22,
                mew=1.5, label="median")
    missing = len(records) - shown
    ys_all = [y for y in (figure_of(r, figure) for r in records) if y is not None]
    if ys_all and min(ys_all) > 0 and max(ys_all) / min(ys_all) >= 100:
        ax.set_yscale("log")
    if numeric:
        if _log_scale(levels, f):
            ax.set_xscale("log")
        if len(levels) <= 12:   # a grid axis: a tick at each of its values
            ax.set_xticks(levels, [_label(v) for v in levels], fontsize=8)
            ax.minorticks_off()
    else:
        ax.set_xticks(range(len(levels)), [_label(v) for v in levels], rotation=45 if len(levels) > 4 else 0,
                      ha="right" if len(levels) > 4 else "center", fontsize=8)
    ax.set_xlabel(name)
    ax.set_ylabel(figure)
    ax.set_title(f"{figure} over {name}" + (f" ({missing} runs without it)" if missing else ""))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)


def figure(plan, records: list[dict]):
    """The sweep's figure (a matplotlib Figure; `draw` saves it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = plot_axes(plan.spec.axes, records)
    if not axes:
        axes = [PlotAxis("run", implicit=True, categorical=True)]
    panels = 1 + len(axes)
    ncols = 2 if panels <= 4 else 3
    nrows = math.ceil(panels / ncols)
    fig, grid = plt.subplots(nrows, ncols, figsize=(6.6 * ncols, 4.9 * nrows), squeeze=False)
    flat = [a for row in grid for a in row]
    fy = axes[1] if len(axes) > 1 else PlotAxis("", implicit=True, categorical=True)
    _map_panel(flat[0], fig, axes[0], fy, records)
    for ax, f in zip(flat[1:], axes):
        _figure_panel(ax, f, plan.figure, records)
    for ax in flat[panels:]:
        ax.set_visible(False)
    n = len(records)
    c = {s: sum(1 for r in records if r["status"] == s) for s in ("pass", "fail", "error", "lost")}
    title = f"{plan.name}: {c['pass']} of {n} runs passed, {c['fail']} failed"
    if c["error"] or c["lost"]:
        title += f", {c['error'] + c['lost']} could not run"
    fig.suptitle(title + (f"\n{plan.spec.description}" if plan.spec.description else ""), fontsize=12)
    fig.tight_layout()
    return fig


def draw(path: Path, plan, records: list[dict]) -> None:
    import matplotlib.pyplot as plt

    fig = figure(plan, records)
    try:
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
