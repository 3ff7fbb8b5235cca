"""The learning-curve figure of ``csql sweep-report -o FIG.png``: per task, success and return against env steps,
one line per setting (the mean over seeds) with its 95% bootstrap interval shaded."""

from __future__ import annotations

from pathlib import Path

from composable_sql.sweep.report import METRICS


def plot_report(report: dict, path: Path) -> None:
    import matplotlib  # deferred: matplotlib, only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: matplotlib, only when plotting

    tasks = list(report["tasks"])
    fig, axes = plt.subplots(len(METRICS), len(tasks), figsize=(4.5 * len(tasks), 3.4 * len(METRICS)),
                             squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    settings = list(dict.fromkeys(s for t in tasks for s in report["tasks"][t]))
    for j, task in enumerate(tasks):
        for setting, data in report["tasks"][task].items():
            color = colors[settings.index(setting) % len(colors)]
            for i, name in enumerate(METRICS):
                pts = [p for p in data["budgets"] if name in p]
                if not pts:
                    continue
                steps = [p["step"] for p in pts]
                ax = axes[i, j]
                ax.plot(steps, [p[name]["mean"] for p in pts], color=color, marker="o", ms=3,
                        label=f"{setting} (n={len(data['seeds'])})" if i == 0 else None)
                ax.fill_between(steps, [p[name]["ci_low"] for p in pts], [p[name]["ci_high"] for p in pts],
                                color=color, alpha=0.2, lw=0)
        axes[0, j].set_title(task, fontsize=10)
        for i, name in enumerate(METRICS):
            axes[i, j].set_xlabel("env steps")
            axes[i, j].set_ylabel(f"{name} (mean over seeds)")
            axes[i, j].grid(alpha=0.3)
        axes[0, j].set_ylim(-0.05, 1.05)
        axes[0, j].legend(fontsize=7)
    fig.suptitle("mean over seeds\nshaded: 95% bootstrap CI (seeds resampled)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
