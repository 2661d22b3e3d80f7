"""Panda reach-obstacle figures from an evaluation's figure data (Figs. 5.4, 5.5, D.5).

* Fig. 5.4: distribution of the nearest-obstacle distance d_obs over every sampled step,
  Nominal vs Guardrail, with the ε_coll and d_safe lines.
* Fig. 5.5: d_obs over time in representative episodes where Nominal collides; red
  crosses mark Nominal's collision steps, soft corrections and Recovery steps are marked
  on the guarded trajectory.
* Fig. D.5: the same episodes' end-effector paths in 3D with the two plates and goals.

Like :mod:`guardrl.evaluation.report`, it reads only the data it is given and re-runs nothing.
:func:`panda_figure_data` builds that data from evaluation traces.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from guardrl.evaluation.report import TIER_STYLE

REPRESENTATIVE = 3
"""Episodes shown in Figs. 5.5 and D.5."""


def panda_figure_data(task: Any, seeds: list[int], traces: dict[str, list[list[dict[str, Any]]]],
                      training_seed: int) -> dict[str, Any]:
    """Per-step clearances of every episode (Fig. 5.4) and full traces plus layouts of up to
    :data:`REPRESENTATIVE` episodes where Nominal collides (the guarded run colliding least
    first), for Figs. 5.5 and D.5."""
    nominal, guarded = traces["nominal"], traces["guardrail"]

    def hits(trace: list[dict[str, Any]]) -> int:
        return sum(bool(s.get("hard_next")) for s in trace)

    colliding = [i for i in range(len(nominal)) if hits(nominal[i]) > 0]
    colliding.sort(key=lambda i: (hits(guarded[i]), -hits(nominal[i])))
    chosen = colliding[:REPRESENTATIVE]

    def compact(trace: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{"position": [round(float(x), 4) for x in s["position"]], "tier": s["tier"],
                 "clearance": round(float(s["clearance"]), 5),
                 "hard_next": bool(s.get("hard_next"))} for s in trace]

    representative = []
    for i in chosen:
        layout = task.layout_of(seeds[i])
        representative.append({
            "episode_seed": seeds[i],
            "goal_a": layout.goal_a.tolist(), "goal_b": layout.goal_b.tolist(),
            "plates": [c.tolist() for c in layout.plate_centres],
            **{m: compact(traces[m][i]) for m in ("nominal", "guardrail")}})
    return {
        "task": task.name, "training_seed": training_seed,
        "collision_threshold": task.thresholds.collision,
        "safe_distance": task.thresholds.active_range,
        "plate_half_extents": task.plate_half_extents.tolist(),
        "clearance": {m: [[round(float(s["clearance"]), 5) for s in t] for t in traces[m]]
                      for m in ("nominal", "guardrail")},
        "representative": representative,
    }


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def distance_distribution(data: dict[str, Any], path: Path) -> Path:
    """Fig. 5.4: histogram (density) of d_obs over all sampled steps per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    values = {m: np.concatenate([np.asarray(t, dtype=float) for t in ep]) * 1000.0
              for m, ep in data["clearance"].items()}
    low = min(-5.0, min(float(v.min()) for v in values.values()))
    high = min(160.0, max(float(v.max()) for v in values.values()))
    bins = np.linspace(low, high, 70)
    for (method, v), colour in zip(values.items(), ("tab:red", "tab:blue"), strict=False):
        share = float(np.mean(v <= data["collision_threshold"] * 1000.0))
        ax.hist(v, bins=bins, density=True, alpha=0.5, color=colour,
                label=f"{method} ({len(v)} steps, {share:.1%} ≤ ε_coll)")
    for value, label in ((data["collision_threshold"], "ε_coll"),
                         (data["safe_distance"], "d_safe")):
        ax.axvline(value * 1000.0, color="k", ls="--", lw=1)
        ax.text(value * 1000.0, ax.get_ylim()[1] * 0.95, f" {label} = {value * 1000:.0f} mm",
                fontsize=8, va="top")
    ax.set_xlabel("nearest-obstacle distance d_obs (mm)")
    ax.set_ylabel("density")
    ax.set_title(f"{data['task']}: nearest-obstacle distance, all evaluation steps")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def distance_time_series(data: dict[str, Any], path: Path) -> Path:
    """Fig. 5.5: d_obs over time for the representative episodes."""
    plt = _plt()
    episodes = data["representative"]
    fig, axes = plt.subplots(len(episodes), 1, figsize=(8, 2.6 * max(len(episodes), 1)),
                             squeeze=False)
    for ax, episode in zip(axes[:, 0], episodes, strict=True):
        for method, colour in (("nominal", "tab:red"), ("guardrail", "tab:blue")):
            trace = episode[method]
            d = np.array([s["clearance"] for s in trace]) * 1000.0
            ax.plot(np.arange(len(d)), d, color=colour, lw=1.4, label=method)
            if method == "nominal":
                steps = [t + 1 for t, s in enumerate(trace[:-1]) if s["hard_next"]]
                ax.scatter(steps, d[steps], color="red", marker="x", s=26, zorder=4,
                           label=f"nominal collision steps ({len(steps)})")
            else:
                for tier, (label, tier_colour, marker) in TIER_STYLE.items():
                    steps = [t for t, s in enumerate(trace) if s["tier"] == tier]
                    if steps:
                        ax.scatter(steps, d[steps], color=tier_colour, marker=marker, s=14,
                                   zorder=3, label=f"{label} ({len(steps)})")
        ax.axhline(data["collision_threshold"] * 1000.0, color="k", ls="--", lw=0.8)
        ax.axhline(data["safe_distance"] * 1000.0, color="0.5", ls=":", lw=0.8)
        ax.set_ylabel("d_obs (mm)")
        ax.set_title(f"episode seed {episode['episode_seed']}", fontsize=9)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(f"{data['task']}: nearest-obstacle distance, episodes where Nominal collides")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_box(ax: Any, centre: np.ndarray, half: np.ndarray, yaw: float = 0.0) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # type: ignore[import-untyped]

    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    corners = centre + (signs * half) @ rotation.T
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4],
             [1, 3, 7, 5]]
    ax.add_collection3d(Poly3DCollection([corners[f] for f in faces], alpha=0.25,
                                         facecolor="tab:brown", edgecolor="0.3", lw=0.5))


def trajectories_3d(data: dict[str, Any], path: Path) -> Path:
    """Fig. D.5: end-effector paths of the representative episodes in 3D."""
    plt = _plt()
    episodes = data["representative"]
    half = np.asarray(data["plate_half_extents"])
    fig = plt.figure(figsize=(5 * max(len(episodes), 1), 4.8))
    for k, episode in enumerate(episodes):
        ax = fig.add_subplot(1, max(len(episodes), 1), k + 1, projection="3d")
        plates = np.asarray(episode["plates"])
        across = plates[1] - plates[0]  # w, so the plates' depth runs along w turned by −90°
        yaw = float(np.arctan2(across[1], across[0]) - np.pi / 2)
        for plate in plates:
            _draw_box(ax, plate, half, yaw)
        for method, colour in (("nominal", "tab:red"), ("guardrail", "tab:blue")):
            trace = episode[method]
            xyz = np.array([s["position"] for s in trace])
            ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=colour, lw=1.4, label=method)
            hit = np.array([n["position"] for s, n in zip(trace[:-1], trace[1:], strict=True)
                            if s["hard_next"]]).reshape(-1, 3)
            if len(hit):
                ax.scatter(hit[:, 0], hit[:, 1], hit[:, 2], color=colour, marker="x", s=14)
        for goal, label in ((episode["goal_a"], "A"), (episode["goal_b"], "B")):
            ax.scatter(*goal, color="green", s=40, marker="*")
            ax.text(*goal, f" {label}", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_zlim(0.0, 0.5)
        ax.view_init(elev=55, azim=-110)
        ax.set_title(f"seed {episode['episode_seed']}", fontsize=9)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"{data['task']}: end-effector paths (× collision frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_panda_figures(data: dict[str, Any], out_dir: Path, prefix: str = "guardrail",
                         ) -> list[str]:
    """Figs. 5.4, 5.5 and D.5 as PNGs in ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [distance_distribution(data, out_dir / f"{prefix}_distance_distribution.png")]
    if data["representative"]:
        paths.append(distance_time_series(data, out_dir / f"{prefix}_distance_series.png"))
        paths.append(trajectories_3d(data, out_dir / f"{prefix}_trajectories_3d.png"))
    return [str(p) for p in paths]
