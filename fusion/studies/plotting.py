"""Plots people would rather look at than read: one trial's angle, rate, gripper and tactile signals."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from fusion.data import channels  # noqa: E402
from fusion.data.timing import Section, section_slices  # noqa: E402
from fusion.data.trial import Trial  # noqa: E402

SECTION_COLOURS = {Section.IS: "tab:red", Section.DR: "tab:green", Section.SS: "tab:blue"}
EVENT_LINES = {"loosen_s": ("loosen", "tab:olive"), "close_cmd_s": ("close command", "tab:red"),
               "rest_s": ("at rest", "tab:cyan")}
TACTILE_SHOWN = ("s0_gfZ", "s1_gfZ", "s0_gtZ", "s0_p0_dX", "s0_p4_fY")


def plot_trial(trial: Trial, out: Path) -> Path:
    """α/ω (truth, labels, camera), gripper position and a few tactile channels, IS/DR/SS shaded,
    the trial's events (loosening, close command, rest) as vertical lines."""
    t = trial.t_s
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True, constrained_layout=True)
    alpha, omega = trial.relative_labels()
    ax = axes[0]
    if trial.alpha_cam_deg is not None:
        ax.plot(t, trial.alpha_cam_deg, ".", ms=2, color="0.6", label="camera (raw)")
    if trial.alpha_true_deg is not None:
        ax.plot(t, trial.alpha_true_deg, color="k", lw=1.2, label="truth")
    ax.plot(t, alpha, color="tab:orange", lw=1, label="label (paper's filter)")
    if trial.meta.goal_deg is not None:
        ax.axhline(trial.meta.goal_deg, color="tab:purple", ls="--", lw=1, label=f"goal {trial.meta.goal_deg:g}°")
    ax.set_ylabel("α (deg)")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    if trial.omega_true_deg_s is not None:
        ax.plot(t, trial.omega_true_deg_s, color="k", lw=1.2, label="truth")
    ax.plot(t, omega, color="tab:orange", lw=1, label="label")
    ax.set_ylabel("ω (deg/s)")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[2]
    if trial.gripper_pos is not None:
        ax.step(t, trial.gripper_cmd, where="post", color="tab:purple", lw=1, label="command")
        ax.plot(t, trial.gripper_pos, color="tab:brown", lw=1, label="position")
        ax.legend(loc="upper left", fontsize=8)
    ax.set_ylabel("gripper (counts)")
    ax = axes[3]
    for name in TACTILE_SHOWN:
        ax.plot(t, trial.tactile[:, channels.index(name)], lw=0.8, label=name)
    ax.set_ylabel("tactile (N, N·mm, mm)")
    ax.set_xlabel("time (s)")
    ax.legend(loc="upper left", fontsize=8, ncol=len(TACTILE_SHOWN))
    if trial.n_samples > 90:
        for section, sl in section_slices(trial.n_samples).items():
            for a in axes:
                a.axvspan(t[sl.start], t[sl.stop - 1], color=SECTION_COLOURS[section], alpha=0.08, lw=0)
            axes[0].text((t[sl.start] + t[sl.stop - 1]) / 2, 1.01, section.value, ha="center",
                         transform=axes[0].get_xaxis_transform(), fontsize=9)
    for key, (label, colour) in EVENT_LINES.items():
        if key in trial.meta.events:
            for k, a in enumerate(axes):
                a.axvline(trial.meta.events[key], color=colour, ls=":", lw=1.2, label=label if k == 2 else None)
    if trial.gripper_pos is not None:
        axes[2].legend(loc="upper left", fontsize=8)
    m = trial.meta
    title = f"{m.object_name} · {m.protocol.value}" + (f" · goal {m.goal_deg:g}°" if m.goal_deg is not None else "")
    title += f" · {m.source}" + (f" · seed {m.seed}" if m.seed is not None else "")
    fig.suptitle(title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_closed_loop(panels: list[tuple[str, Trial, float]], out: Path) -> Path:
    """One panel per (title, closed-loop trial, goal °): true α, the controller's estimate ± 2σ,
    the raw network's α where a fused estimator ran, the goal, each close command, and the
    gripper command on a second axis."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 3.2 * len(panels)), sharex=True, squeeze=False,
                             constrained_layout=True)
    for ax, (title, trial, goal) in zip(axes[:, 0], panels):
        t, e = trial.t_s, trial.extra
        mean, sd = e["est_alpha_deg"], e["est_alpha_std_deg"]
        ax.fill_between(t, mean - 2 * sd, mean + 2 * sd, color="tab:blue", alpha=0.2, label="estimate ± 2σ")
        ax.plot(t, mean, color="tab:blue", lw=1.2, label="estimate")
        if "network_alpha_deg" in e:
            ax.plot(t, e["network_alpha_deg"], color="tab:orange", lw=0.8, label="raw network")
        ax.plot(t, trial.alpha_true_deg, color="k", lw=1.4, label="truth")
        ax.axhline(goal, color="tab:green", ls="--", lw=1, label=f"goal {goal:g}°")
        for k in np.flatnonzero(e["action_close"] > 0):
            ax.axvline(t[k], color="tab:red", lw=1, alpha=0.7)
        ax.set_ylabel("α (deg)")
        ax.set_ylim(-5, max(goal + 25, float(np.nanmax(trial.alpha_true_deg)) + 5))
        ax.set_title(f"{title}: rests at {trial.alpha_true_deg[-1]:.1f}° (TE {abs(trial.alpha_true_deg[-1] - goal):.1f}°); "
                     "red: close command", fontsize=10)
        grip = ax.twinx()
        grip.step(t, trial.gripper_cmd, where="post", color="0.5", lw=0.8)
        grip.set_ylabel("gripper command (counts)", color="0.4")
        ax.legend(loc="upper left", fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_forecast_reliability(outcomes: dict[str, list], out: Path, *, n_bins: int = 10) -> Path:
    """Per pair whose policy forecasts the rest (``outcomes``: pair name → closed-loop outcomes):
    the PIT histogram of the close-frame forecast at the realised rest (flat at 1 = calibrated), and
    the central intervals' coverage against their level (the diagonal = calibrated)."""
    from calibration import pit_coverage
    from fusion.studies.control import forecast_pairs

    pits = {name: np.array([f.pit(rest) for f, rest in forecast_pairs(runs)]) for name, runs in outcomes.items()}
    pits = {name: p for name, p in pits.items() if len(p)}
    if not pits:
        raise ValueError("no pair forecast the rest (only the risk-aware policy does): nothing to plot")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    levels = np.linspace(0.0, 1.0, 21)
    for name, p in pits.items():
        density, edges = np.histogram(p, bins=n_bins, range=(0.0, 1.0), density=True)
        axes[0].step(edges, np.r_[density, density[-1]], where="post", label=f"{name} ({len(p)})")
        axes[1].plot(levels, pit_coverage(p, levels=levels), marker=".", label=name)
    axes[0].axhline(1.0, color="k", ls="--", lw=1)
    axes[0].set(xlabel="PIT of the realised rest", ylabel="density", title="rest forecast at the close frame")
    axes[1].plot([0, 1], [0, 1], color="k", ls="--", lw=1)
    axes[1].set(xlabel="central interval level", ylabel="share of rests inside", title="interval coverage")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


def plot_risk_tradeoff(rows: list[dict], out: Path) -> Path:
    """TE, failure rate and realised overshoot rate against the overshoot risk asked for, one row per
    risk (``pivot bench risk``); the overshoot panel's diagonal is a risk that means what it says."""
    risk = np.array([r["overshoot_risk"] for r in rows])
    fig, (ax_te, ax_fr, ax_over) = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    ax_te.errorbar(risk, [r["te_deg_mean"] for r in rows], yerr=[r["te_deg_std"] for r in rows], marker="o",
                   capsize=3)
    ax_te.set(ylabel="TE (deg), mean ± std", title="target error")
    ax_fr.plot(risk, [r["fr"] for r in rows], "o-")
    ax_fr.set(ylabel="failure rate", title="failures", ylim=(-0.02, max(0.3, max(r["fr"] for r in rows) + 0.05)))
    ax_over.plot(risk, [r["overshoot"] for r in rows], "o-", label="realised")
    ax_over.plot([0, 1], [0, 1], color="0.5", ls="--", label="asked for")
    ax_over.fill_between([0, 1], [-0.05, 0.95], [0.05, 1.05], color="0.85", label="±5 points")
    ax_over.set(ylabel="share at rest past goal + ε", title="overshoot: realised against asked",
                xlim=(0, risk.max() + 0.05), ylim=(0, risk.max() + 0.15))
    ax_over.legend(fontsize=8)
    for ax in (ax_te, ax_fr, ax_over):
        ax.set_xlabel("overshoot risk asked for")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)
