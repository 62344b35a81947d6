"""Probe summary: every committed MAPPO run's noise-free success against its speed, one point
per run and action choice, with the planner and the target region (success >= 0.95 at
>= 22 m/s) marked. Where the learners sit relative to one another: the options that made
them faster made them less safe, and the other way round (docs/experiments.md). Usage:

    python docs/probes/frontier.py [OUT.png]     # default docs/frontier.png

Reads the evaluations kept in each trial folder under results/*/trials and
results/probes/*/trials and the per-seed rows (`runs.json`) of results/, its grids and its
probes (1,000 episodes each, the ideal scenario, sampled and greedy; each run once), and
results/mpc.json for the planner. Prints the runs it plotted, fastest last. The probes' run
folders it reads were dropped from the tree after 8f53e11 (their summaries stay): run it in a
checkout of 8f53e11 to redraw docs/frontier.png.
"""
import glob
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

BAR_SUCCESS, BAR_SPEED = 0.95, 22.0  # m/s


def _trial_folders():
    """(name, {policy: ideal-scenario result}) of each MAPPO trial folder that keeps its
    evaluations (eval_k5_sample.json, eval_k5_greedy.json)."""
    for d in sorted(glob.glob("results/probes/*/trials/*") + glob.glob("results/*/trials/*")):
        try:
            with open(os.path.join(d, "config.json")) as f:
                algo = json.load(f)["train"]["algo"]
            ideal = {}
            for p in ("sample", "greedy"):
                with open(os.path.join(d, f"eval_k5_{p}.json")) as f:
                    ideal[p] = json.load(f)["results"]["ideal"]
        except (OSError, KeyError, ValueError):
            continue
        if algo == "mappo":
            yield d, ideal


def _summaries():
    """The same from the per-seed rows (runs.json) of results/, its grids and its probes: the
    runs whose folders were not kept with their evaluations."""
    found = {}
    for path in sorted(glob.glob("results/runs.json") + glob.glob("results/*/runs.json")
                       + glob.glob("results/probes/*/runs.json")):
        with open(path) as f:
            for row in json.load(f):
                if row.get("algo") == "mappo" and row.get("scenario") == "ideal":
                    name = f"{os.path.dirname(path)}/{row['run']}"
                    found.setdefault(name, {})[row["policy"]] = row
    for name, ideal in found.items():
        if {"sample", "greedy"} <= set(ideal):
            yield name, ideal


def runs():
    """Every committed MAPPO run once (a run that two summaries share, such as a grid's trials
    reused by another grid, has the same numbers and counts once)."""
    unique = {}
    for name, ideal in list(_trial_folders()) + list(_summaries()):
        key = tuple(round(float(ideal[p][m]), 6) for p in ("sample", "greedy")
                    for m in ("success_rate", "avg_speed"))
        unique.setdefault(key, (name, ideal))
    return list(unique.values())


def main() -> None:
    out = sys.argv[1] if len(sys.argv) > 1 else "docs/frontier.png"
    rows = sorted(runs(), key=lambda r: r[1]["sample"]["avg_speed"])
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.fill_between([BAR_SPEED, 27], BAR_SUCCESS, 1.0, color="0.9", zorder=0,
                    label=f"target: >= {BAR_SUCCESS} at >= {BAR_SPEED:g} m/s")
    for d, ideal in rows:
        s, g = ideal["sample"], ideal["greedy"]
        ax.plot([s["avg_speed"], g["avg_speed"]], [s["success_rate"], g["success_rate"]],
                color="0.75", lw=0.6, zorder=1)
        print(f"{d}: sampled {s['success_rate']:.3f} at {s['avg_speed']:.2f} m/s, "
              f"greedy {g['success_rate']:.3f} at {g['avg_speed']:.2f} m/s")
    ax.scatter([r[1]["sample"]["avg_speed"] for r in rows],
               [r[1]["sample"]["success_rate"] for r in rows], s=18, color="C0",
               label=f"MAPPO, sampled ({len(rows)} runs)", zorder=2)
    ax.scatter([r[1]["greedy"]["avg_speed"] for r in rows],
               [r[1]["greedy"]["success_rate"] for r in rows], s=18, facecolors="none",
               edgecolors="C1", label="the same runs, greedy", zorder=2)
    with open("results/mpc.json") as f:
        mpc = json.load(f)
    ax.scatter([mpc["avg_speed"]], [mpc["success_rate"]], marker="*", s=120, color="C2",
               label="planner (true state)", zorder=3)
    ax.set_xlabel("average AV speed [m/s]")
    ax.set_ylabel("success rate, no noise")
    ax.set_title("Noise-free success against speed, one point per run (1,000 episodes)",
                 fontsize=10)
    ax.set_xlim(17, 27)
    ax.set_ylim(0.8, 1.0)  # the few runs below 0.8 are left out of view (printed above)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}: {len(rows)} runs")


if __name__ == "__main__":
    main()
