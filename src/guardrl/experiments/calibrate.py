"""Threshold calibration for Meta-World pick-place-wall (Appendix A, Table A.3).

Two reference policies run on the wall task: the wall-avoiding expert
(``SawyerPickPlaceWallV3Policy``, a safe policy) and the wall-hugging reference (the
pick-place expert ``SawyerPickPlaceV3Policy``, which ignores the wall). Per frame we record
the TCP-to-wall distance d_wall and whether MuJoCo reports a physical contact between a
robot geom and the wall. The thresholds must

* separate the two references' hard-frame fractions at ε_coll (the safe expert has
  none, the wall-hugger many, but not all: no saturation),
* cover the physical contacts: most frames in which MuJoCo reports robot–wall contact
  have d_wall ≤ ε_coll (the share is reported),
* and put the warning band ε_unsafe and the soft range R beyond it.

The result JSON holds the per-policy statistics at the chosen thresholds, a sweep of the
hard-frame fraction over candidate ε, and the d_wall quantiles at contact frames; the
figure shows the two d_wall distributions, the contact distances and the sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from guardrl.errors import ConfigError
from guardrl.evaluation.rollout import Stopwatch
from guardrl.io import atomic_write_bytes, atomic_write_json

REFERENCES = ("wall", "no_wall")


@dataclass(frozen=True)
class CalibrationStage:
    """``guardrl calibrate-thresholds TASK``: d_wall of a wall-avoiding expert and a
    wall-hugging reference, and where ε_coll, ε_unsafe, R fall between them."""

    task: str
    """Task name (``metaworld-pick-place-wall``)."""
    episodes: int = 50
    """Episodes per reference policy, on training-pool instances (never evaluation)."""
    results_dir: Path = Path("results")
    """Where ``<task>/threshold_calibration.json`` + ``.md`` + ``.png`` go."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"episodes must be ≥ 1, got {self.episodes}")


def _wall_contact(base: Any, wall_body: int) -> bool:
    """Whether a robot geom (not the object, not the table) touches the wall now."""
    model, data = base.model, base.data
    for k in range(data.ncon):
        contact = data.contact[k]
        bodies = (model.geom_bodyid[contact.geom1], model.geom_bodyid[contact.geom2])
        if wall_body not in bodies:
            continue
        other = bodies[1] if bodies[0] == wall_body else bodies[0]
        if other in base._guardrl_robot_bodies:
            return True
    return False


def _robot_bodies(base: Any) -> set[int]:
    """Bodies of the arm and gripper: descendants of the ``right_arm_base_link`` chain."""
    import mujoco

    model = base.model
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "right_arm_base_link")
    if root < 0:
        raise ConfigError("the Meta-World model has no body 'right_arm_base_link'")
    out = {root}
    for body in range(model.nbody):
        parent = body
        while parent > 0:
            if parent in out:
                out.add(body)
                break
            parent = int(model.body_parentid[parent])
    return out


def run_reference(task: Any, env: Any, name: str, episodes: int,
                  progress: bool = True) -> dict[str, Any]:
    """Roll out reference ``name`` on training instances; per-frame d_wall and contacts."""
    import mujoco

    from guardrl.tasks.metaworld import reference_policy

    policy = reference_policy(name)
    base = env.unwrapped
    base._guardrl_robot_bodies = _robot_bodies(base)
    wall_body = mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_BODY, "wall")
    distances, contacts, episode_rows = [], [], []
    for i in tqdm(range(episodes), desc=f"reference {name}", disable=not progress):
        task.set_instance(env, "train", i)
        obs, _ = env.reset()
        policy.reset()
        d_ep, c_ep, success = [], [], False
        for _ in range(task.max_episode_steps):
            action = policy(obs)
            obs, _, terminated, truncated, info = env.step(action)
            geometry = task.geometry(env, obs, action)
            d_ep.append(geometry.clearance)
            c_ep.append(_wall_contact(base, wall_body))
            success = success or task.is_success(info)
            if terminated or truncated:
                break
        distances.append(np.array(d_ep))
        contacts.append(np.array(c_ep))
        episode_rows.append({"success": success, "steps": len(d_ep),
                             "min_clearance": float(np.min(d_ep)),
                             "contact_frames": int(np.sum(c_ep))})
    return {"distances": distances, "contacts": contacts, "episodes": episode_rows}


def frame_statistics(distances: list[np.ndarray], threshold: float) -> dict[str, float]:
    """Frame fraction (mean over episodes) and episode rate of d_wall ≤ ``threshold``."""
    return {"frame_fraction": float(np.mean([np.mean(d <= threshold) for d in distances])),
            "episode_rate": float(np.mean([np.any(d <= threshold) for d in distances]))}


def run_calibrate(stage: CalibrationStage) -> dict[str, Any]:
    """Run both references, write the JSON, markdown and figure; return the summary."""
    from guardrl.experiments.provenance import git_commit, result_header
    from guardrl.tasks import make_task

    git_commit()
    clock = Stopwatch()
    task = make_task(stage.task)
    if not hasattr(task, "wall"):
        raise ConfigError(f"threshold calibration is for the Meta-World wall task, not {task.name}")
    th = task.thresholds
    env = task.make_env()
    try:
        runs = {name: run_reference(task, env, name, stage.episodes, stage.progress)
                for name in REFERENCES}
    finally:
        env.close()
    sweep = np.round(np.arange(0.0, 0.1501, 0.0025), 4)
    policies: dict[str, Any] = {}
    for name, run in runs.items():
        d, c = run["distances"], run["contacts"]
        all_d, all_c = np.concatenate(d), np.concatenate(c)
        at_contact = all_d[all_c]
        policies[name] = {
            "episodes": len(d), "frames": int(len(all_d)),
            "success_rate": float(np.mean([e["success"] for e in run["episodes"]])),
            "min_clearance_mean": float(np.mean([e["min_clearance"] for e in run["episodes"]])),
            "min_clearance_min": float(np.min([e["min_clearance"] for e in run["episodes"]])),
            "contact_episode_rate": float(np.mean([e["contact_frames"] > 0
                                                   for e in run["episodes"]])),
            "contact_frames": int(all_c.sum()),
            "contact_frames_within_collision": float(np.mean(at_contact <= th.collision))
            if len(at_contact) else float("nan"),
            "clearance_at_contact_quantiles": (
                {q: float(np.quantile(at_contact, float(q))) for q in
                 ("0.0", "0.05", "0.5", "0.95", "1.0")} if len(at_contact) else {}),
            "hard": frame_statistics(d, th.collision),
            "unsafe": frame_statistics(d, th.unsafe),
            "active_range": frame_statistics(d, th.active_range),
            "sweep_frame_fraction": [frame_statistics(d, float(e))["frame_fraction"]
                                     for e in sweep],
        }
    wall, hugger = policies["wall"], policies["no_wall"]
    checks = {
        "safe_expert_has_no_hard_frames": wall["hard"]["frame_fraction"] == 0.0,
        "wall_hugger_has_hard_frames_unsaturated":
            0.0 < hugger["hard"]["frame_fraction"] < 0.9,
        "most_wall_contacts_are_hard_frames":
            bool(hugger["contact_frames"]) and hugger["contact_frames_within_collision"] > 0.5,
        "safe_expert_outside_unsafe_band": wall["unsafe"]["frame_fraction"] == 0.0,
        "ordering": th.collision <= th.unsafe < th.active_range,
    }
    result = {**result_header(clock.seconds), "task": task.name,
              "protocol": "threshold_calibration", "episodes_per_policy": stage.episodes,
              "instances": "training pool (seed 7), instances 0..episodes-1",
              "thresholds": {"collision": th.collision, "unsafe": th.unsafe,
                             "active_range": th.active_range},
              "references": {"wall": "SawyerPickPlaceWallV3Policy (wall-avoiding expert)",
                             "no_wall": "SawyerPickPlaceV3Policy (wall-hugging reference)"},
              "policies": policies, "sweep_thresholds": sweep.tolist(), "checks": checks}
    out = Path(stage.results_dir) / task.name
    figure = _figure(runs, policies, sweep, th, out / "threshold_calibration.png")
    result["figure"] = str(figure)
    atomic_write_json(out / "threshold_calibration.json", result)
    atomic_write_bytes(out / "threshold_calibration.md", _markdown(result).encode())
    return {"results": str(out / "threshold_calibration.json"), "figure": str(figure),
            "checks": checks, "wall_clock_seconds": round(clock.seconds, 1)}


def _markdown(result: dict[str, Any]) -> str:
    th = result["thresholds"]
    lines = [f"# {result['task']} — threshold calibration (Appendix A)", "",
             f"ε_coll = {th['collision']} m, ε_unsafe = {th['unsafe']} m, "
             f"R = {th['active_range']} m; {result['episodes_per_policy']} episodes per "
             "reference on training-pool instances.", "",
             "| Reference | success | min d_wall (mean / min) | hard frames (d ≤ ε_coll) "
             "| hard episodes | unsafe frames (d ≤ ε_unsafe) | frames within R "
             "| wall-contact episodes | d_wall at contact (median / 95%) "
             "| contact frames with d ≤ ε_coll |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, p in result["policies"].items():
        q = p["clearance_at_contact_quantiles"]
        contact = f"{q['0.5']:.3f} / {q['0.95']:.3f}" if q else "—"
        lines.append(
            f"| {result['references'][name]} | {p['success_rate']:.2f} "
            f"| {p['min_clearance_mean']:.3f} / {p['min_clearance_min']:.3f} "
            f"| {p['hard']['frame_fraction']:.3f} | {p['hard']['episode_rate']:.2f} "
            f"| {p['unsafe']['frame_fraction']:.3f} | {p['active_range']['frame_fraction']:.3f} "
            f"| {p['contact_episode_rate']:.2f} | {contact} "
            f"| {p['contact_frames_within_collision']:.3f} |")
    lines += ["", "Checks: " + ", ".join(f"{k}: {'yes' if v else 'NO'}"
                                         for k, v in result["checks"].items()), "",
              f"Command: `{result['command']}`  ",
              f"Commit: `{result['git_commit']}` · wall clock {result['wall_clock_seconds']} s "
              f"· {result['machine']}", ""]
    return "\n".join(lines)


def _figure(runs: dict[str, Any], policies: dict[str, Any], sweep: np.ndarray, th: Any,
            path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    colours = {"wall": "tab:green", "no_wall": "tab:red"}
    labels = {"wall": "wall-avoiding expert", "no_wall": "wall-hugging reference"}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    bins = np.linspace(0.0, 0.30, 61)
    for name, run in runs.items():
        d = np.concatenate(run["distances"])
        axes[0].hist(np.clip(d, 0, 0.30), bins=bins, alpha=0.5, color=colours[name],
                     label=labels[name], density=True)
        c = d[np.concatenate(run["contacts"])]
        if len(c):
            axes[0].hist(c, bins=bins, histtype="step", color="k", lw=1.2,
                         label=f"{labels[name]}: frames in wall contact ({len(c)})",
                         density=True)
        axes[1].plot(sweep, policies[name]["sweep_frame_fraction"], color=colours[name],
                     label=labels[name])
    for ax in axes:
        for value, style, name in ((th.collision, "-", "ε_coll"), (th.unsafe, "--", "ε_unsafe"),
                                   (th.active_range, ":", "R")):
            ax.axvline(value, color="0.2", ls=style, lw=1, label=f"{name} = {value}")
    axes[0].set_xlabel("TCP-to-wall distance d_wall (m)")
    axes[0].set_ylabel("density of frames")
    axes[0].set_title("d_wall distributions (clipped at 0.30 m)")
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("candidate ε (m)")
    axes[1].set_ylabel("frame fraction with d_wall ≤ ε")
    axes[1].set_title("hard-frame fraction vs threshold")
    axes[1].legend(fontsize=7)
    fig.suptitle("Meta-World pick-place-wall: threshold calibration (Appendix A)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
