"""Thigh-joint torque-speed samples against the DC-motor envelope: the paper's Fig. 5.

`mujica eval` saves, per task, subsampled (q, qd, applied torque, desired torque) of the four thigh
joints (FR, FL, RR, RL) in `torque_speed.npz` as `<task>/q`, `<task>/qd`, `<task>/tau`,
`<task>/desired`, each (n, 4). This module measures the share of samples outside the envelope
(`share_outside`, `summarize`) and draws them (`plot_torque_speed`). The envelope itself is
`mujica.motor.torque_limits`, never re-derived here.
"""

from __future__ import annotations

import numpy as np
import torch

from mujica import motor, robot
from mujica.config import ConfigError
from mujica.evaluate.tasks import TASKS  # the evaluation's order (paper Fig. 6)

ARRAYS = ("q", "qd", "tau", "desired")
TRUNCATE = 100.0  # N*m: the paper truncates its torque axis here
MAX_POINTS = 20_000  # per series and panel: enough to see the density, small enough to draw fast


def task_order(tasks) -> list[str]:
    """`tasks` in the evaluation's canonical order, unknown names after them, sorted."""
    tasks = set(tasks)
    return [t for t in TASKS if t in tasks] + sorted(tasks - set(TASKS))


def _thigh_limits(q: np.ndarray, qd: np.ndarray, knee_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(tau_min, tau_max), each (n, 4), of the thigh joints from thigh-only (n, 4) state."""
    n = q.shape[0]
    cols = list(robot.THIGH_IDS)
    # float64 so the envelope adds no rounding of its own on top of the float32 samples
    q_full = torch.zeros(n, robot.NUM_JOINTS, dtype=torch.float64)
    qd_full = torch.zeros(n, robot.NUM_JOINTS, dtype=torch.float64)
    q_full[:, cols] = torch.from_numpy(np.asarray(q, dtype=np.float64))
    qd_full[:, cols] = torch.from_numpy(np.asarray(qd, dtype=np.float64))
    lo, hi = motor.torque_limits(q_full, qd_full, knee_fraction=knee_fraction, envelope=True)
    return lo[:, cols].numpy(), hi[:, cols].numpy()


def _check(name: str, a) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != len(robot.THIGH_IDS):
        raise ValueError(f"{name} must be (n, 4) thigh samples (FR, FL, RR, RL), got shape {a.shape}")
    return a


def share_outside(q, qd, tau, knee_fraction: float = 0.5, tolerance: float = 1e-3) -> np.ndarray:
    """Per thigh joint (FR, FL, RR, RL), the share of samples with torque outside the envelope.

    A sample is outside when tau < tau_min - tolerance or tau > tau_max + tolerance at its (q, qd).
    The tolerance (N*m) absorbs float32 rounding: applied torques of a policy trained with the
    envelope sit on or inside it, and a clipped torque stored as float32 can land a hair past the
    float64 boundary. No samples: NaN shares.
    """
    q, qd, tau = _check("q", q), _check("qd", qd), _check("tau", tau)
    if not (q.shape == qd.shape == tau.shape):
        raise ValueError(f"q, qd, tau shapes differ: {q.shape}, {qd.shape}, {tau.shape}")
    if q.shape[0] == 0:
        return np.full(len(robot.THIGH_IDS), np.nan)
    lo, hi = _thigh_limits(q, qd, knee_fraction)
    tau = np.asarray(tau, dtype=np.float64)
    outside = (tau < lo - tolerance) | (tau > hi + tolerance)
    return outside.mean(axis=0)


def load(npz_path: str) -> dict[str, dict[str, np.ndarray]]:
    """{task: {"q", "qd", "tau", "desired": (n, 4) arrays}} from a torque_speed.npz, tasks in order."""
    try:
        data = np.load(npz_path)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{npz_path}: cannot read torque-speed samples ({e})") from None
    with data:
        tasks = task_order(k.split("/", 1)[0] for k in data.files if "/" in k)
        out = {}
        for task in tasks:
            missing = [a for a in ARRAYS if f"{task}/{a}" not in data.files]
            if missing:
                raise ConfigError(f"{npz_path}: task {task!r} lacks {', '.join(missing)}")
            out[task] = {a: data[f"{task}/{a}"] for a in ARRAYS}
    return out


def _json_shares(shares: np.ndarray) -> list[float | None]:
    # None, not NaN, so results.json stays strict JSON
    return [None if np.isnan(s) else float(s) for s in shares]


def summarize(npz_path: str, knee_fraction: float = 0.5) -> dict[str, dict]:
    """{task: {"applied": [4 shares], "desired": [4 shares], "samples": n}}: results.json's
    torque_speed.share_outside. Shares per thigh joint FR, FL, RR, RL; None when a task has no samples."""
    out = {}
    for task, a in load(npz_path).items():
        out[task] = {
            "applied": _json_shares(share_outside(a["q"], a["qd"], a["tau"], knee_fraction)),
            "desired": _json_shares(share_outside(a["q"], a["qd"], a["desired"], knee_fraction)),
            "samples": int(a["q"].shape[0]),
        }
    return out


def envelope_curve(leg_index: int, knee_fraction: float = 0.5, points: int = 401):
    """(speeds, tau_min, tau_max) of one thigh's envelope over [-no_load, +no_load] at its default
    angle (the thigh's limits do not depend on the angle; only the calf's do)."""
    joint = robot.THIGH_IDS[leg_index]
    w0 = robot.NO_LOAD_SPEED[joint]
    speeds = torch.linspace(-w0, w0, points, dtype=torch.float64)
    q = torch.tensor(robot.DEFAULT_JOINT_POS, dtype=torch.float64).repeat(points, 1)
    qd = torch.zeros(points, robot.NUM_JOINTS, dtype=torch.float64)
    qd[:, joint] = speeds
    lo, hi = motor.torque_limits(q, qd, knee_fraction=knee_fraction, envelope=True)
    return speeds.numpy(), lo[:, joint].numpy(), hi[:, joint].numpy()


def _subsample(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if x.size <= MAX_POINTS:
        return x, y
    keep = rng.choice(x.size, MAX_POINTS, replace=False)
    return x[keep], y[keep]


def plot_torque_speed(npz_path: str, out_png: str, title: str = "", knee_fraction: float = 0.5) -> str:
    """Fig. 5 style: one row per task, columns front thigh (FR+FL) and rear thigh (RR+RL); applied
    and desired torque against joint speed over the shaded feasible region. Returns out_png."""
    import matplotlib
    matplotlib.use("Agg")  # files only: no display on training machines
    import matplotlib.collections
    import matplotlib.pyplot as plt

    data = load(npz_path)
    if not data:
        raise ConfigError(f"{npz_path}: no torque-speed samples")
    groups = (("front thigh", (0, 1)), ("rear thigh", (2, 3)))
    fig, axes = plt.subplots(len(data), 2, figsize=(9, 3.0 * len(data)), squeeze=False)
    rng = np.random.default_rng(0)  # fixed seed: the same file always draws the same figure
    for row, (task, a) in enumerate(data.items()):
        applied = share_outside(a["q"], a["qd"], a["tau"], knee_fraction)
        desired = share_outside(a["q"], a["qd"], a["desired"], knee_fraction)
        for col, (name, legs) in enumerate(groups):
            ax = axes[row, col]
            speeds, lo, hi = envelope_curve(legs[0], knee_fraction)
            # closed boundary: upper limit left to right, lower limit back
            xs = np.concatenate([speeds, speeds[::-1]])
            ys = np.concatenate([hi, lo[::-1]])
            ax.fill(xs, ys, facecolor="tab:green", alpha=0.2, edgecolor="none", label="feasible region")
            ax.plot(np.append(xs, xs[0]), np.append(ys, ys[0]), color="tab:green", lw=1.2)
            qd = a["qd"][:, legs].ravel()
            for key, colour, label in (("desired", "tab:red", "desired torque"), ("tau", "tab:blue", "applied torque")):
                x, y = _subsample(qd, a[key][:, legs].ravel(), rng)
                ax.scatter(x, y, s=2, alpha=0.3, color=colour, lw=0, rasterized=True, label=label)
            # equal samples per joint, so the pooled share is the mean of the two joints' shares
            ax.text(0.02, 0.97, f"outside: applied {100 * np.mean(applied[list(legs)]):.1f}%, "
                    f"desired {100 * np.mean(desired[list(legs)]):.1f}%",
                    transform=ax.transAxes, va="top", fontsize=8,
                    bbox=dict(facecolor="white", alpha=0.7, edgecolor="none"))
            ax.set_ylim(-TRUNCATE, TRUNCATE)
            ax.set_title(f"{task}: {name}", fontsize=9)
            ax.set_xlabel("joint speed (rad/s)")
            ax.set_ylabel("torque (N·m)")
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    legend = fig.legend(handles, labels, loc="lower center", ncol=3, markerscale=4, frameon=False)
    for h in legend.legend_handles:  # the dots' alpha is for density, not for the key
        if isinstance(h, matplotlib.collections.PathCollection):
            h.set_alpha(1.0)
    head = f"{title}: " if title else ""
    fig.suptitle(f"{head}thigh torque vs speed (torque axis truncated to ±{TRUNCATE:.0f} N·m)", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
