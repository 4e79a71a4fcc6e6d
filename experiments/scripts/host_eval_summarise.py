"""The table of experiments/results/host_eval_20261222/README.md from its runs' timeline.json
and curve.csv:

  python experiments/scripts/host_eval_summarise.py

For each run: the first evaluation that met the paper's target (lambda* <= 0.65 and every
speed completed, curve.csv's paper_target_met), in seconds since the process started
(timeline.json), with its lambda* and env steps; when the training chunk was compiled and
the first chunk dispatched (marked from e5fe8f4 on; before it, when it was done); and
the median time an evaluation took (marked from call 2's new code on)."""

import csv
import json
import pathlib
import statistics

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "host_eval_20261222"


def row(run: pathlib.Path) -> str:
    events = json.loads((run / "timeline.json").read_text())["events"]
    first_at = {e["event"]: e["s"] for e in reversed(events)}
    with open(run / "curve.csv", newline="") as f:
        met = {int(r["env_steps"]) for r in csv.DictReader(f) if r["paper_target_met"] == "True"}
    evals = [e for e in events if e["event"] in ("evaluation", "final evaluation")]
    first = next((e for e in evals if e["env_steps"] in met), None)
    reached = (
        f"{first['s']:.2f} s ({first['global_ratio'][0]:.3f} at {first['env_steps'] / 1e3:.0f} k)" if first else "-"
    )
    dispatched = first_at.get("first training chunk dispatched", first_at["first training chunk done"])
    took = [e["took_s"] for e in evals if "took_s" in e]
    took_s = f"{statistics.median(took):.2f}" if took else "-"
    return f"| {run.name} | {reached} | {first_at['training chunk compiled']:.2f} | {dispatched:.2f} | {took_s} |"


if __name__ == "__main__":
    print("| run | paper's target first met | chunk compiled (s) | first chunk dispatched (s) | an evaluation (s) |")
    print("| --- | --- | --- | --- | --- |")
    for run in sorted(p for p in RESULTS.iterdir() if (p / "timeline.json").is_file()):
        print(row(run))
