"""Writes an evaluation summary (from `metrics.summarise`) as report.json, table.md and figures;
`evaluate` runs the sweep of a controller and writes its report (`python -m lehpa_mjx.eval`).

Figures follow the paper: per-interface RMS bars (Figs 8-10), ratios per speed
(Fig. 11); plus HEI forces and joint angles over a gait cycle. Matplotlib is
used through `matplotlib.figure.Figure` (Agg canvas), never pyplot state.
"""

import json
import math
import pathlib
import time

import jax
import numpy as np

from lehpa_mjx.sim import constants
from lehpa_mjx.eval import metrics, protocol

TERMINATED_MARK = "✗"  # marks a speed at which the controller's episode ended early
PASSIVE_COLOR = "tab:gray"
POLICY_COLOR = "tab:blue"
# Display names (matplotlib mathtext) of the HEI components.
LATEX_NAMES = {
    "T_pitch": r"$T_{pitch}$",
    "F_S": r"$F_S$",
    "F_V": r"$F_V$",
    "F_nRT": r"$F_{nRT}$",
    "F_tRT": r"$F_{tRT}$",
    "F_nRS": r"$F_{nRS}$",
    "F_tRS": r"$F_{tRS}$",
    "F_nLT": r"$F_{nLT}$",
    "F_tLT": r"$F_{tLT}$",
    "F_nLS": r"$F_{nLS}$",
    "F_tLS": r"$F_{tLS}$",
}
RMS_FIGURES = {  # file -> (title, interface name in constants.REWARD_INTERFACES)
    "rms_back.png": ("HEI RMS at the back (cf. paper Fig. 8)", "back"),
    "rms_right_thigh.png": ("HEI RMS at the right thigh (cf. paper Fig. 9)", "right_thigh"),
    "rms_right_shank.png": ("HEI RMS at the right shank (cf. paper Fig. 10)", "right_shank"),
}


def _unit(name):
    return constants.HEI_UNITS[constants.HEI_COMPONENTS.index(name)]


def _json_ready(x):
    """Non-finite floats -> None (strict JSON has no NaN/inf)."""
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _fmt(x, digits=2):
    return "n/a" if x is None else f"{x:.{digits}f}"


def _paper_available(summary):
    """True when the summary's speeds are the paper's, so Table 4 columns line up."""
    return tuple(summary["speeds_kmh"]) == tuple(float(s) for s in constants.EVAL_SPEEDS_KMH)


def _ratio_table(summary, names, paper):
    speeds, terminated = summary["speeds_kmh"], summary["terminated"]
    header = (
        ["F"]
        + [f"λ{s + 1} {v:g} km/h" + (f" {TERMINATED_MARK}" if terminated[s] else "") for s, v in enumerate(speeds)]
        + ["λ̄ (Eq. 8)"]
    )
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name in names:
        comp = summary["components"][name]
        ref = constants.PAPER_TABLE4.get(name) if paper else None
        cells = []
        for s, lam in enumerate(comp["ratio"]):
            cell = _fmt(lam) + (f" ({ref[s]:.2f})" if ref else "")
            cells.append(cell + (f" {TERMINATED_MARK}" if terminated[s] else ""))
        mean = _fmt(comp["weighted_ratio"]) + (f" ({ref[-1]:.2f})" if ref else "")
        cells.append(mean + (f" {TERMINATED_MARK}" if not summary["all_speeds_completed"] else ""))
        lines.append("| " + " | ".join([name] + cells) + " |")
    return lines


def format_table(summary):
    """Markdown of the paper's Table 4 layout: this policy's λ with the paper's in parentheses."""
    paper = _paper_available(summary)
    policy = summary["policy"]
    policy_str = policy if isinstance(policy, str) else json.dumps(policy, sort_keys=True)
    lines = ["# HEI force ratios (paper Table 4 layout)", "", f"Policy: `{policy_str}`", ""]
    if "subject" in summary:
        lines += [f"Subject: {summary['subject']['name']} (sha256 {summary['subject']['sha256'][:12]})", ""]
    if summary.get("subject_note"):
        lines += [f"**{summary['subject_note']}**", ""]
    if not summary["all_speeds_completed"]:
        failed = ", ".join(f"{s:g}" for s in summary["terminated_speeds_kmh"])
        lines += [
            f"**INCOMPLETE: the episode terminated early at {failed} km/h "
            f"(columns marked {TERMINATED_MARK}).** Those speeds failed; their ratios "
            "come from the shortened run, so the weighted averages and global ratios "
            f"below (marked {TERMINATED_MARK}) are not comparable to the paper's.",
            "",
        ]
    lines += [
        "Ratio λ = RMS(policy) / RMS(passive) per speed (Eq. 7) and weighted average λ̄ "
        f"with μ = {summary['speed_weights']} (Eq. 8)."
        + (
            " Paper's Table 4 value in parentheses."
            if paper
            else " Speeds differ from the paper's: no paper values shown."
        ),
        "",
    ]
    lines += _ratio_table(summary, metrics.TABLE4_COMPONENTS, paper)
    mark = "" if summary["all_speeds_completed"] else f" {TERMINATED_MARK}"
    lines += [
        "",
        f"**Global ratio λ\\* (Eq. 9, left leg = right leg by Eq. 10): "
        f"{_fmt(summary['global_ratio'], 3)}{mark}** (paper: {constants.PAPER_GLOBAL_RATIO:.2f})",
        "",
        "## Left leg (not in the paper, which assumes Eq. 10)",
        "",
    ]
    lines += _ratio_table(summary, metrics.LEFT_COMPONENTS, paper=False)
    lines += [
        "",
        f"**Global ratio λ\\* with each leg's own ratios: {_fmt(summary['global_ratio_both_legs'], 3)}{mark}**",
        "",
        "## RMS values (Eq. 6): policy / passive",
        "",
    ]
    speeds = summary["speeds_kmh"]
    header = ["F", "unit"] + [
        f"{v:g} km/h" + (f" {TERMINATED_MARK}" if t else "") for v, t in zip(speeds, summary["terminated"])
    ]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, comp in summary["components"].items():
        cells = [f"{p:.2f} / {q:.2f}" for p, q in zip(comp["rms_policy"], comp["rms_passive"])]
        lines.append("| " + " | ".join([name, comp["unit"]] + cells) + " |")
    return "\n".join(lines) + "\n"


def _mark_terminated(ax, speeds, terminated):
    for x, t in zip(range(len(speeds)), terminated):
        if t:
            ax.annotate(
                f"{TERMINATED_MARK} terminated",
                (x, 1.0),
                xycoords=("data", "axes fraction"),
                ha="center",
                va="bottom",
                color="tab:red",
                fontsize=8,
            )


def plot_rms_interface(out_path, summary, interface, title):
    """Grouped bars of RMS per speed, passive vs policy, one panel per component (Figs 8-10)."""
    i = constants.REWARD_INTERFACES.index(interface)
    names = [constants.HEI_COMPONENTS[j] for j in constants.REWARD_COMPONENTS[i]]
    speeds, terminated = summary["speeds_kmh"], summary["terminated"]
    x = np.arange(len(speeds))
    width = 0.38
    from matplotlib.figure import Figure  # here, not at import: 0.8 s a run's start need not pay
    from matplotlib.patches import Patch

    fig = Figure(figsize=(3.6 * len(names), 3.6), layout="constrained")
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names):
        comp = summary["components"][name]
        ax.bar(x - width / 2, comp["rms_passive"], width, label="passive", color=PASSIVE_COLOR)
        ax.bar(
            x + width / 2,
            comp["rms_policy"],
            width,
            label="policy",
            color=POLICY_COLOR,
            hatch=["//" if t else "" for t in terminated],
            edgecolor="white",
        )
        ax.set_xticks(x, [f"{s:g}" for s in speeds])
        ax.set_xlabel("walking speed (km/h)")
        ax.set_ylabel(f"RMS of {LATEX_NAMES[name]} ({_unit(name)})")
        ax.grid(axis="y", alpha=0.3)
        _mark_terminated(ax, speeds, terminated)
    handles, labels = axes[0].get_legend_handles_labels()
    if any(terminated):
        handles.append(Patch(facecolor=POLICY_COLOR, hatch="//", edgecolor="white"))
        labels.append(f"policy, episode terminated early ({TERMINATED_MARK})")
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9)
    fig.suptitle(title)
    fig.savefig(out_path, dpi=120)
    return out_path


def plot_ratios(out_path, summary):
    """λ per speed per component with a line at 1.0 (cf. paper Fig. 11), next to the paper's."""
    speeds, terminated = summary["speeds_kmh"], summary["terminated"]
    paper = _paper_available(summary)
    panels = [("this policy: back and right leg", metrics.TABLE4_COMPONENTS, "policy")]
    if paper:
        panels.append(("paper Table 4", metrics.TABLE4_COMPONENTS, "paper"))
    panels.append(("this policy: left leg", metrics.LEFT_COMPONENTS, "policy"))
    colors = {n: f"C{k}" for k, n in enumerate(metrics.TABLE4_COMPONENTS)}
    colors.update({n: colors[metrics.LEFT_TO_RIGHT[n]] for n in metrics.LEFT_COMPONENTS})
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.4 * len(panels), 4.8), layout="constrained")
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    for ax, (title, names, source) in zip(axes, panels):
        for name in names:
            if source == "paper":
                lam = constants.PAPER_TABLE4[name][: len(speeds)]
            else:
                lam = [np.nan if v is None else v for v in summary["components"][name]["ratio"]]
            ax.plot(speeds, lam, marker="o", color=colors[name], label=LATEX_NAMES[name])
        ax.axhline(1.0, color="k", lw=1, ls="--", label="passive (λ = 1)")
        ax.set_xticks(speeds, [f"{s:g}" for s in speeds])
        ax.set_xlabel("walking speed (km/h)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.2))
        if source == "policy":
            for s, t in zip(speeds, terminated):
                if t:
                    ax.axvline(s, color="tab:red", alpha=0.3, lw=6)
    axes[0].set_ylabel("λ = RMS policy / RMS passive (Eq. 7)")
    if any(terminated):
        fig.suptitle(f"red bands: episode terminated early ({TERMINATED_MARK})", color="tab:red", fontsize=9)
    fig.savefig(out_path, dpi=120)
    return out_path


def plot_hei_over_cycle(out_path, phase, forces_by_controller):
    """The 11 HEI components over a gait cycle, one line per controller.

    Args:
      phase: (n_samples,) gait-cycle phase in [0, 1].
      forces_by_controller: controller name (e.g. passive / oracle / policy) ->
        (n_samples, n_hei) HEI components in HEI_COMPONENTS order (N m, N).
    """
    phase_pct = 100.0 * np.asarray(phase)
    # Row 0: back (+ legend slot); row 1: right leg; row 2: left leg.
    slots = {0: (0, 0), 1: (0, 1), 2: (0, 2)}
    slots.update({k: (1, k - 3) for k in range(3, 7)})
    slots.update({k: (2, k - 7) for k in range(7, 11)})
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 8), layout="constrained")
    axes = fig.subplots(3, 4, sharex=True)
    handles = []
    for label, forces in forces_by_controller.items():
        forces = np.asarray(forces)
        if forces.shape != (phase_pct.shape[0], len(constants.HEI_COMPONENTS)):
            raise ValueError(f"{label}: forces must be (n_samples, 11), got {forces.shape}")
        for k, name in enumerate(constants.HEI_COMPONENTS):
            (line,) = axes[slots[k]].plot(phase_pct, forces[:, k], lw=1.2, label=label)
        handles.append(line)
    for k, name in enumerate(constants.HEI_COMPONENTS):
        ax = axes[slots[k]]
        ax.set_title(LATEX_NAMES[name], fontsize=10)
        ax.set_ylabel(f"{LATEX_NAMES[name]} ({constants.HEI_UNITS[k]})")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    for ax in axes[2]:
        ax.set_xlabel("gait cycle (%)")
    axes[0, 3].axis("off")
    axes[0, 3].legend(handles, list(forces_by_controller), loc="center", title="controller")
    fig.suptitle("HEI forces over the gait cycle (rows: back, right leg, left leg)")
    fig.savefig(out_path, dpi=110)
    return out_path


def plot_joint_angles_over_cycle(out_path, phase, exo_angles, human_angles, joint_names):
    """Exo and human joint angles over a gait cycle, one panel per joint.

    Args:
      phase: (n_samples,) gait-cycle phase in [0, 1].
      exo_angles, human_angles: (n_samples, n_joints) angles in rad (plotted in deg).
      joint_names: (n_joints,) names, e.g. ("hip_r", "knee_r", ...).
    """
    phase_pct = 100.0 * np.asarray(phase)
    exo, human = np.degrees(np.asarray(exo_angles)), np.degrees(np.asarray(human_angles))
    n = len(joint_names)
    if exo.shape != (phase_pct.shape[0], n) or human.shape != exo.shape:
        raise ValueError(f"angles must be (n_samples, {n}), got {exo.shape} and {human.shape}")
    ncols = 2 if n % 3 and not n % 2 else min(n, 3)  # 4 joints: 2 x 2; 6: 2 x 3
    nrows = -(-n // ncols)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * ncols, 3.0 * nrows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, squeeze=False)).ravel()
    for k, name in enumerate(joint_names):
        ax = axes[k]
        ax.plot(phase_pct, human[:, k], color="k", ls="--", lw=1.2, label="human")
        ax.plot(phase_pct, exo[:, k], color=POLICY_COLOR, lw=1.2, label="exoskeleton")
        ax.set_title(name, fontsize=10)
        ax.set_ylabel("angle (deg)")
        if k + ncols >= n:  # lowest panel of its column
            ax.set_xlabel("gait cycle (%)")
            ax.xaxis.set_tick_params(labelbottom=True)
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.axis("off")
    axes[0].legend(fontsize=8)
    fig.suptitle("Joint angles over the gait cycle")
    fig.savefig(out_path, dpi=110)
    return out_path


def write_report(out_dir, summary):
    """Writes report.json, table.md, rms_*.png and ratios.png into `out_dir`.

    Returns:
      name -> path of each file written.
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"report.json": out_dir / "report.json", "table.md": out_dir / "table.md"}
    paths["report.json"].write_text(json.dumps(_json_ready(summary), indent=2, allow_nan=False) + "\n")
    paths["table.md"].write_text(format_table(summary))
    for file_name, (title, interface) in RMS_FIGURES.items():
        paths[file_name] = plot_rms_interface(out_dir / file_name, summary, interface, title)
    paths["ratios.png"] = plot_ratios(out_dir / "ratios.png", summary)
    return paths


def evaluate(out_dir, policy_fn, identity, env_config, *, speeds_kmh, cycles: int, under_test: int, walker, note=""):
    """The sweep (lehpa_mjx.eval.protocol) of the controller under test (0 passive mode, 1 the
    oracle, 2 `policy_fn`, named by `identity`) on `walker`, against passive mode and the
    oracle: report.json, table.md and the figures into out_dir (`note`: the report's subject_note);
    returns the summary."""
    start = time.time()
    result = protocol.run_sweep(
        policy_fn,
        env_config,
        tuple(speeds_kmh),
        cycles,
        progress=True,
        policy_key=identity.get("manifest_sha256"),
    )
    elapsed = time.time() - start

    summary = metrics.summarise(
        result.rms[under_test],
        result.rms[0],
        terminated=result.terminated[under_test].tolist(),
        speeds_kmh=tuple(speeds_kmh),
        policy=identity,
        config={"env": env_config.to_dict(), "cycles": cycles, "warmup_cycles": 1},
    )
    summary["oracle_global_ratio"] = float(
        metrics.global_ratio(
            dict(
                zip(
                    constants.HEI_COMPONENTS,
                    metrics.weighted_ratio(metrics.normalised_ratio(result.rms[1], result.rms[0]).T),
                )
            )
        )
    )
    summary["subject"] = walker.identity()
    summary["subject_note"] = note
    summary["wall_clock_s"] = elapsed
    summary["device"] = jax.devices()[0].device_kind
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_report(out_dir, summary)

    nominal = protocol.nominal_speed_index(speeds_kmh)
    forces = {}
    for k, name in enumerate(result.controllers):
        phase, forces[name] = protocol.fold_cycle(result, nominal, result.hei[k, nominal])
    plot_hei_over_cycle(out_dir / "hei_over_cycle.png", phase, forces)
    phase, exo = protocol.fold_cycle(result, nominal, result.exo_angles[under_test, nominal])
    _, human = protocol.fold_cycle(result, nominal, result.human_angles[nominal])
    plot_joint_angles_over_cycle(out_dir / "joint_angles_over_cycle.png", phase, exo, human, constants.ACTION_JOINTS)
    return summary
