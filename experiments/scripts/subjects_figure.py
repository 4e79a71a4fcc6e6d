"""lambda* per subject of each controller, from the committed evaluation reports.

`python experiments/scripts/subjects_figure.py` reads
experiments/results/subjects/<subject>/<controller>/report.json, prints the table of
docs/subjects.md and draws its figure, docs/figures/lambda_by_subject.png.
"""

import json
import pathlib

from matplotlib.figure import Figure

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results"
SUBJECTS = ("subject01", "opencap_subject2", "opencap_subject3", "opencap_subject4", "opencap_subject5")
CONTROLLERS = {  # name in the figure -> its folder under each subject's
    "best": "best",
    "robust before (subject01's gait)": "robust_subject01",
    "robust (five walkers)": "robust",
}
TABLE4 = ("T_pitch", "F_S", "F_V", "F_nRT", "F_tRT", "F_nRS", "F_tRS")


def report(controller: str, subject: str) -> dict:
    return json.loads((RESULTS / "subjects" / subject / CONTROLLERS[controller] / "report.json").read_text())


def main() -> None:
    values, oracle = {c: [] for c in CONTROLLERS}, []
    for subject in SUBJECTS:
        cells = []
        for controller in CONTROLLERS:
            r = report(controller, subject)
            values[controller].append(r["global_ratio"])
            largest = max(r["components"][c]["weighted_ratio"] for c in TABLE4)
            cells.append(f"{r['global_ratio']:.3f} ({largest:.2f})")
        oracle.append(r["oracle_global_ratio"])
        print(f"| {subject} | {oracle[-1]:.3f} | " + " | ".join(cells) + " |")
    loo = json.loads((RESULTS / "robust_loo5" / "opencap_subject5" / "report.json").read_text())["global_ratio"]
    fig = Figure(figsize=(9, 4.2))
    ax = fig.subplots()
    width = 0.8 / (len(CONTROLLERS) + 1)
    x = range(len(SUBJECTS))
    ax.bar([i - 0.4 + width / 2 for i in x], oracle, width, label="oracle (privileged)", color="0.7")
    for k, (name, ys) in enumerate(values.items(), start=1):
        ax.bar([i - 0.4 + width / 2 + k * width for i in x], ys, width, label=name)
    ax.plot([len(SUBJECTS) - 1 + 0.4 - width / 2], [loo], "k*", ms=12, label="robust without subject 5 (leave-one-out)")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.45, color="tab:red", lw=0.8, ls="--", label="goal on subjects 2-5 (0.45)")
    ax.set_xticks(list(x), [s.replace("opencap_", "") for s in SUBJECTS])
    ax.set_ylabel("lambda* (Eq. 9; passive mode = 1)")
    ax.set_ylim(0, 2.3)
    ax.legend(fontsize=7.5, ncol=2, loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Each walker's own sweep (2.8-5.6 km/h on its stride), CPU evaluations", fontsize=10)
    fig.tight_layout()
    out = RESULTS.parent.parent / "docs" / "figures" / "lambda_by_subject.png"
    fig.savefig(out, dpi=110)
    print(out)


if __name__ == "__main__":
    main()
