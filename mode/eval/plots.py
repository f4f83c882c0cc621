"""Eval results for people: the per-task success bar chart and the printed table."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def plot_success(info: dict[str, Any], path: Path) -> str | None:
    """Bar chart of per-task success (mean over seeds, spread as error bars)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    tasks = info["tasks"]
    means = [info["per_task"][t]["success_mean"] for t in tasks]
    stds = [info["per_task"][t]["success_std"] for t in tasks]
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(tasks) + 2), 4))
    ax.bar(range(len(tasks)), means, yerr=stds, color="#4C72B0", capsize=3)
    ax.set_xticks(range(len(tasks)), [t.removesuffix("-v3") for t in tasks], rotation=60,
                  ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    agg = info["aggregate"]
    ax.set_title(f"{info['agent']}: mean {agg['success_mean']:.2f} +- {agg['success_std']:.2f} "
                 f"over seeds {info['seeds']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def format_table(info: dict[str, Any]) -> str:
    rows = [f"{'task':<30} {'success':>8} {'+-':>6} {'length':>7}"]
    for task in info["tasks"]:
        t = info["per_task"][task]
        rows.append(f"{task:<30} {t['success_mean']:>8.2f} {t['success_std']:>6.2f} "
                    f"{t['mean_length']:>7.1f}")
    a = info["aggregate"]
    rows.append(f"{'mean':<30} {a['success_mean']:>8.2f} {a['success_std']:>6.2f}")
    lat = (f"; replan latency median {a['replan_ms_median']:.1f} ms, p95 "
           f"{a['replan_ms_p95']:.1f} ms" if a["replan_ms_median"] is not None else "")
    rows.append(f"{a['episodes']} episodes ({a['failed_with_error']} with errors) in "
                f"{a['wall_s']:.1f} s; mean step latency {a['step_ms_mean'] or 0:.2f} ms{lat}")
    return "\n".join(rows)
