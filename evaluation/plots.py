"""PNG plots of one or several reports (one curve per model): AR@N, AR@1 vs threshold, per-condition
bars and the robustness sweeps. Uses matplotlib's object API (no pyplot, no global backend), so it
runs headless and never touches a caller's matplotlib state."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

Reports = Mapping[str, Mapping[str, Any]]  # label (model name) → report dict


def _value(v: float | None) -> float:
    return float("nan") if v is None else float(v)


def _figure(width: float = 5.0, height: float = 3.6):
    fig = Figure(figsize=(width, height))
    return fig, fig.subplots()


def recall_ylim(values: list[float]) -> tuple[float, float]:
    """The recall axis from a round 5 % below the lowest value to 100 %: models at 98-100 % are told
    apart, and an axis that starts above 0 is labelled as such by its ticks."""
    finite = [v for v in values if np.isfinite(v)]
    low = min(finite, default=0.0)
    return max(0.0, 5.0 * np.floor((low - 1.0) / 5.0)), 100.5


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_ar_curve(reports: Reports, path: Path) -> Path:
    """AR@N against N (N = 1..25)."""
    fig, ax = _figure()
    plotted: list[float] = []
    for label, report in reports.items():
        ns = [int(n) for n in report["AR@N"]]
        values = [_value(v) for v in report["AR@N"].values()]
        plotted += values
        ax.plot(ns, values, marker="o", markersize=3, label=label)
    ax.set(
        xlabel="N (top-N retrievals)", ylabel="AR@N (%)", title="Average Recall@N", ylim=recall_ylim(plotted)
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_threshold(reports: Reports, path: Path) -> Path:
    """AR@1 against the positive threshold (10–25 m)."""
    fig, ax = _figure()
    plotted: list[float] = []
    for label, report in reports.items():
        curve = report["AR@1_vs_threshold"]
        values = [_value(v) for v in curve.values()]
        plotted += values
        ax.plot([float(t) for t in curve], values, marker="o", markersize=3, label=label)
    ax.set(
        xlabel="positive threshold (m)",
        ylabel="AR@1 (%)",
        title="AR@1 against threshold",
        ylim=recall_ylim(plotted),
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_conditions(reports: Reports, path: Path) -> Path:
    """Per-condition R@1, one marker per model in each condition's column (a dot plot, not bars: the
    axis starts near the lowest value, and a bar that does not start at 0 misleads)."""
    conditions: list[str] = []
    for report in reports.values():
        conditions += [c for c in report["R@1_by_condition"] if c not in conditions]
    fig, ax = _figure(min(10.0, max(5.0, 1.1 * len(conditions) + 2.5)))
    spread = 0.6 / max(1, len(reports))
    x = np.arange(len(conditions))
    plotted: list[float] = []
    for i, (label, report) in enumerate(reports.items()):
        values = [_value(report["R@1_by_condition"].get(c)) for c in conditions]
        plotted += values
        ax.plot(x + (i - (len(reports) - 1) / 2) * spread, values, "o", markersize=5, label=label)
    ax.set_xticks(x, [c or "(none)" for c in conditions])
    ax.set(ylabel="R@1 (%)", title="R@1 by condition", ylim=recall_ylim(plotted))
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="lower left")
    return _save(fig, path)


def plot_misses(misses: Mapping[str, Mapping[str, int]], queries: int, path: Path) -> Path:
    """Wrong top-1 answers of each model (a row) in each folder of hits (one marker per training seed),
    of ``queries`` asked: one seed's luck shows as a marker far from its row's others."""
    folders: list[str] = []
    for per_folder in misses.values():
        folders += [f for f in per_folder if f not in folders]
    labels = list(misses)
    fig, ax = _figure(6.5, max(2.5, 0.45 * len(labels) + 1.2))
    y = np.arange(len(labels))
    for j, folder in enumerate(folders):
        values = [misses[label].get(folder, np.nan) for label in labels]
        ax.plot(values, y, "os^Dv"[j % 5], markersize=6, alpha=0.8, label=folder, linestyle="none")
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set(xlabel=f"queries wrong at top-1 (of {queries})", title="Misses per training seed")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3, axis="x")
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def plot_noise(reports: Reports, path: Path) -> Path:
    """AR@1 against the image Gaussian-noise intensity α."""
    fig, ax = _figure()
    plotted: list[float] = []
    for label, report in reports.items():
        points = report.get("robustness", {}).get("image_noise", [])
        values = [_value(p["AR@1"]) for p in points]
        plotted += values
        ax.plot([p["alpha"] for p in points], values, marker="o", label=label)
    ax.set(xlabel="noise intensity α (image in [0, 1])", ylabel="AR@1 (%)", title="Image Gaussian noise")
    ax.set_ylim(*recall_ylim(plotted))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_extrinsic(reports: Reports, path: Path) -> Path:
    """AR@1 over the (t_e, r_e) extrinsic-error grid, in the order the grid was run."""
    fig, ax = _figure(6.0)
    ticks: list[str] = []
    plotted: list[float] = []
    for label, report in reports.items():
        points = report.get("robustness", {}).get("extrinsic", [])
        ticks = ticks if len(ticks) >= len(points) else [f"{p['t_e']:g} m\n{p['r_e_deg']:g}°" for p in points]
        values = [_value(p["AR@1"]) for p in points]
        plotted += values
        ax.plot(range(len(points)), values, marker="o", label=label)
    ax.set_xticks(range(len(ticks)), ticks, fontsize=7)
    ax.set(xlabel="extrinsic error (t_e, r_e)", ylabel="AR@1 (%)", title="Extrinsic calibration error")
    ax.set_ylim(*recall_ylim(plotted))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def write_plots(out_dir: str | Path, reports: Reports) -> list[str]:
    """Every plot the reports have data for, as PNGs under ``out_dir``; returns their file names."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [
        plot_ar_curve(reports, out_dir / "ar_at_n.png"),
        plot_threshold(reports, out_dir / "ar1_vs_threshold.png"),
        plot_conditions(reports, out_dir / "r1_by_condition.png"),
    ]
    if any(r.get("robustness", {}).get("image_noise") for r in reports.values()):
        written.append(plot_noise(reports, out_dir / "ar1_vs_image_noise.png"))
    if any(r.get("robustness", {}).get("extrinsic") for r in reports.values()):
        written.append(plot_extrinsic(reports, out_dir / "ar1_vs_extrinsic_error.png"))
    return [p.name for p in written]
