"""Evaluation of a controller against passive mode (paper section IV, Eq. (6)-(10)).

metrics (Eq. (6)-(10)), protocol (the walking-speed sweep), report (report.json, table.md,
figures; `evaluate`, the eval command's), policies (a `--policy` argument as a function),
robustness (the suite), oscillation (the fidelity measures under controllers), sim2sim
(the export's C build on C MuJoCo); `python -m lehpa_mjx.eval` is __main__.
"""
