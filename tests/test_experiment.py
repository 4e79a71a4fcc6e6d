"""The paper's evaluation during training (lehpa_mjx.training.evaluation): the goals' logic by
hand, the selection through a checkpoint, and a tiny two-seed run of lehpa_mjx.training
end to end (the loop's resume: test_training.py)."""

import concurrent.futures
import csv
import json
import math
import types

import jax
import numpy as np
import pytest

from lehpa_mjx.infra import background, tensorboard_log
from lehpa_mjx import env as env_lib, policy_numpy, training
from lehpa_mjx.infra import timeline as timeline_lib
from lehpa_mjx.training import evaluation as selection
from lehpa_mjx.sim import constants

N_SPEEDS, N_HEI = len(constants.EVAL_SPEEDS_KMH), len(constants.HEI_COMPONENTS)


def _passive_rms():
    return np.linspace(1.0, 50.0, N_SPEEDS * N_HEI).reshape(N_SPEEDS, N_HEI)


def test_goals_by_hand():
    passive = _passive_rms()
    no_stop = np.zeros(N_SPEEDS, bool)
    ev = selection.evaluation(0.4 * passive, passive, no_stop)
    # Every ratio 0.4: lambda* = 0.4 * sum_i w_i sum_j k_ij = 0.4.
    assert ev.global_ratio == pytest.approx(0.4, rel=1e-9)
    assert ev.max_ratio == pytest.approx(0.4) and ev.best_targets_met and ev.paper_target_met
    # One Table 4 component at one speed at passive level: lambda* still low, goal missed.
    worse = 0.4 * passive
    shank_ft = constants.HEI_COMPONENTS.index("F_tRS")
    worse[2, shank_ft] = passive[2, shank_ft]
    ev = selection.evaluation(worse, passive, no_stop)
    assert ev.global_ratio < 0.45 and ev.max_ratio == pytest.approx(1.0)
    assert not ev.best_targets_met and ev.paper_target_met
    # A left-leg component is not a Table 4 component (Eq. (10) takes the right leg).
    left = 0.4 * passive
    left[:, constants.HEI_COMPONENTS.index("F_tLS")] = 2.0 * passive[:, constants.HEI_COMPONENTS.index("F_tLS")]
    assert selection.evaluation(left, passive, no_stop).best_targets_met
    # An early termination at any speed fails both goals and ranks below completed runs.
    stopped = no_stop.copy()
    stopped[4] = True
    ev_stop = selection.evaluation(0.3 * passive, passive, stopped)
    assert not ev_stop.paper_target_met and not ev_stop.best_targets_met
    assert ev_stop.score() < selection.evaluation(0.9 * passive, passive, no_stop).score()
    # lambda* of 0.5: the paper's goal, not the best goal.
    ev = selection.evaluation(0.5 * passive, passive, no_stop)
    assert ev.paper_target_met and not ev.best_targets_met


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_two_seeds_train_evaluate_and_export(tmp_path, no_key_reuse_checks):
    """Two seeds, two chunks, the paper's sweep after each and at the end, the exports."""
    config = training.TrainConfig.from_dict(
        {
            "env": {"delta": "paper", "reward_hei": "rms"},
            "td3": {
                "num_envs": 4,
                "batch_size": 32,
                "buffer_capacity": 4096,
                "warmup_steps": 8,
                "actor_hidden": [32, 32],
                "critic_hidden": [32, 32],
            },
            "run": {
                "chunk_iterations": 4,
                "seeds": 2,
                "total_env_steps": 32,
                "eval_every_chunks": 1,
                "eval_cycles": 1,
                "checkpoint_every_chunks": 2,
                "eval_on": "host",  # beside training, as on an accelerator (and the device: below)
            },
        }
    )
    summary = training.run(config, tmp_path, name="smoke", progress=False)
    assert summary["stopped_by"] == "budget" and summary["env_steps_per_seed"] == 32
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["32"]
    log = _rows(tmp_path / "log.csv")
    assert [(int(r["seed"]), int(r["env_steps"])) for r in log] == [(0, 16), (1, 16), (0, 32), (1, 32)]
    # A chunk in which no episode ended leaves its episode columns empty, never "nan".
    assert "nan" not in (tmp_path / "log.csv").read_text()
    assert all((r["episode_return"] == "") == (float(r["episodes"]) == 0) for r in log)
    curve = _rows(tmp_path / "curve.csv")
    # Per seed: after each chunk, then the final one (of the same state as the last chunk's).
    assert [int(r["env_steps"]) for r in curve if r["seed"] == "0"] == [16, 32, 32]
    assert len(summary["selected"]["global_ratio"]["values"]) == 2
    lam = [float(r["global_ratio"]) for r in curve]
    assert all(np.isfinite(lam)) and summary["oracle_global_ratio"] < 1.0
    for k in range(2):  # the selected snapshot is the best of the three
        rows = [r for r in curve if int(r["seed"]) == k]
        best = max(
            rows,
            key=lambda r: (
                r["best_targets_met"] == "True",
                r["all_speeds_completed"] == "True",
                -float(r["global_ratio"]),
            ),
        )
        assert summary["selected"]["global_ratio"]["values"][k] == pytest.approx(float(best["global_ratio"]))
        assert summary["selected_env_steps"][k] == int(best["env_steps"])
    # TensorBoard beside log.csv: the same numbers, per seed, at the env step.
    scalars = tensorboard_log.read_scalars(tmp_path)
    for k in range(2):
        rows = [r for r in curve if int(r["seed"]) == k]
        steps, values = zip(*scalars[f"eval/lambda_star/seed{k}"])
        assert steps == (16, 32, 32)
        assert values == pytest.approx([float(r["global_ratio"]) for r in rows], rel=1e-6)
        assert len(scalars[f"eval/lambda_bar_F_nRS/seed{k}"]) == 3
        train_rows = [r for r in log if int(r["seed"]) == k]
        for column in ("critic_loss", "actor_loss", "steps_per_s"):
            steps, values = zip(*scalars[f"train/{column}/seed{k}"])
            assert steps == (16, 32)
            assert values == pytest.approx([float(r[column]) for r in train_rows], rel=1e-6)

    # Each seed's exported policy; the two seeds are different networks.
    seeds = [policy_numpy.load_flat(tmp_path / f"seed{k}") for k in range(2)]
    obs = np.random.default_rng(0).normal(size=(16, 25)).astype(np.float32) * 5.0
    actions = [policy(obs) for policy in seeds]
    assert np.abs(actions[0] - actions[1]).max() > 1e-4
    # The top-level export is the best seed's, and the report is its evaluation.
    best = summary["best_seed"]
    top = policy_numpy.load_flat(tmp_path)
    np.testing.assert_array_equal(top(obs), actions[best])
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["global_ratio"] == pytest.approx(summary["exported"]["global_ratio"], rel=1e-9)
    assert top.manifest["training_config"]["env"]["reward_hei"] == "rms"
    assert (tmp_path / "curve.png").stat().st_size > 0

    # The timeline: every stage once, in the order the run goes through them, its times
    # from the process start (before the run's clock, which curve.csv counts from).
    events = json.loads((tmp_path / "timeline.json").read_text())["events"]
    names = [e["event"] for e in events]
    assert names[-1] == "results written"
    assert names.index("environment built") < names.index("run clock started")
    for stage in (
        "environment built",
        "run clock started",
        "training chunk compiled",
        "init compiled and run",
        "evaluation sweep compiled",
        "passive/oracle sweep compiled and run",
        "host loop ready",
        "first training chunk dispatched",
        "first training chunk done",
        "final evaluation",
    ):
        assert names.count(stage) == 1, stage
    first_chunk = names.index("first training chunk done")
    assert first_chunk > names.index("training chunk compiled") and first_chunk > names.index("init compiled and run")
    times = [e["s"] for e in events]
    assert times == sorted(times) and times[0] > 0
    periodic = [e for e in events if e["event"] == "evaluation"]
    assert [e["env_steps"] for e in periodic] == [16, 32]
    assert periodic[-1]["global_ratio"] == pytest.approx([float(r["global_ratio"]) for r in curve[2:4]], abs=1e-4)


def test_the_selection_survives_a_checkpoint(tmp_path):
    """What a checkpoint keeps of the evaluation (host JSON and the selected parameters)
    gives back each seed's selected snapshot, its evaluation, the first time to the
    paper's target and the passive/oracle baseline; no sweep runs (fake evaluations)."""
    config = training.TrainConfig.from_dict({"run": {"seeds": 2}, "td3": {"actor_hidden": [8], "critic_hidden": [8]}})
    env = env_lib.ExoEnv(config.env)
    passive = _passive_rms()
    baseline = (passive, 0.5 * passive, np.zeros(N_SPEEDS, bool))

    def params(scale):  # two seeds' actor and normaliser, stacked
        return types.SimpleNamespace(
            learner=types.SimpleNamespace(actor_params={"w": scale * np.ones((2, 3))}),
            normalizer={"mean": scale * np.ones((2, 25))},
        )

    def evaluation_with_log():
        ev = selection.PaperEvaluation(env, config, "x")
        ev.sweeps.baseline = concurrent.futures.Future()
        ev.sweeps.baseline.set_result(baseline)
        ev.open(tmp_path, lambda: 7.0, None, tensorboard_log.ScalarLog(tmp_path))
        return ev

    ev = evaluation_with_log()
    no_stop = np.zeros(N_SPEEDS, bool)
    for scale, ratios, steps in ((1.0, (0.6, 0.9), 16), (2.0, (0.7, 0.4), 32)):
        evals = [selection.evaluation(r * passive, passive, no_stop) for r in ratios]
        ev.selection.record(training.policy_params(params(scale)), evals, steps, 7.0)
    host, selected = ev.checkpoint(params(3.0))
    restored = selection.PaperEvaluation(env, config, "x")
    restored.restore(json.loads(json.dumps(host)), selected)  # as the checkpoint's JSON item stores it
    for k, (ratio, steps, scale) in enumerate(((0.6, 16, 1.0), (0.4, 32, 2.0))):
        snap = restored.selection.selected[k]
        assert snap.evaluation.global_ratio == pytest.approx(ratio) and snap.env_steps == steps
        np.testing.assert_array_equal(snap.params["actor"]["w"], scale * np.ones(3))
    assert restored.selection.first_paper_target == [(7.0, 16), (7.0, 32)]
    np.testing.assert_array_equal(restored.passive_and_oracle()[0], passive)
    assert restored.passive_and_oracle()[1].global_ratio == pytest.approx(0.5)


def test_host_and_device_evaluations_agree(tmp_path):
    """The host's evaluation (one compiled speed, the speeds on threads of their own,
    begun by `start` and recorded by `collect`) gives the device's vmapped sweep's RMS and
    terminations for the same two seeds' policies, and both mark the timeline."""
    config = training.TrainConfig.from_dict(
        {"td3": {"actor_hidden": [8], "critic_hidden": [8]}, "run": {"seeds": 2, "eval_cycles": 1}}
    )
    env = env_lib.ExoEnv(config.env)
    programs = training.make_programs(env, config.td3, config.run)
    state = programs.compile_init().result()
    # Constant actions, seed 0's zero and seed 1's not: random networks make the walk fall,
    # chaotic enough that float32 rounding, fused otherwise, moves the RMS by 2e-3; these
    # complete every speed, to 1.2e-4 (as the baseline against the eval command, test_eval_cli).
    actor = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), state.learner.actor_params)
    actor = jax.tree_util.tree_map_with_path(
        lambda path, x: (
            x + (np.arange(2) == 1).reshape((2,) + (1,) * (x.ndim - 1)) * 0.05
            if "bias" in jax.tree_util.keystr(path)
            else x
        ),
        actor,
    )
    state = types.SimpleNamespace(learner=types.SimpleNamespace(actor_params=actor), normalizer=state.normalizer)
    passive = _passive_rms()
    results = {}
    for where in ("host", "device"):
        ev = selection.PaperEvaluation(env, config.with_run(eval_on=where), "x")
        assert ev.sweeps.on_host == (where == "host")
        ev.sweeps.baseline = concurrent.futures.Future()
        ev.sweeps.baseline.set_result((passive, passive, np.zeros(N_SPEEDS, bool)))
        ev.sweeps.compiled = background.in_background(lambda: ev.sweeps.trace(programs.abstract_state).compile())
        marks = timeline_lib.Timeline()
        (tmp_path / where).mkdir()
        ev.open(tmp_path / where, lambda: 7.0, None, tensorboard_log.ScalarLog(tmp_path / where), marks)
        ev.start(state, 16)
        assert len(ev._pending) == (1 if where == "host" else 0)
        ev.collect(wait=True)
        assert not ev._pending and [e["event"] for e in marks.events] == ["evaluation"]
        assert marks.events[0]["env_steps"] == 16
        results[where] = ev.selection.latest
        assert [int(r["env_steps"]) for r in _rows(tmp_path / where / "curve.csv")] == [16, 16]
    for host, device in zip(results["host"], results["device"]):
        np.testing.assert_allclose(host.rms, device.rms, rtol=5e-4)  # 1.2e-4 seen: rounding
        np.testing.assert_array_equal(host.terminated, device.terminated)
    assert results["host"][0].global_ratio != pytest.approx(results["host"][1].global_ratio)  # two policies


def test_scalar_log_keeps_curves_only(tmp_path):
    """lehpa_mjx.train's rows: finite numbers become scalars; steps, clocks, nan and text do not."""
    log = tensorboard_log.ScalarLog(tmp_path)
    log.write(
        "train",
        {
            "env_steps": 64,
            "wall_time_s": 1.5,
            "episode_return": float("nan"),
            "termination_rate": 0.25,
            "critic_loss": 3.0,
            "note": "x",
        },
        step=64,
    )
    log.write("train", {"env_steps": 128, "episode_return": 12.5, "termination_rate": 0.0}, step=128)
    log.write("eval", {"eval_return": 100.0, "global_ratio": 0.5}, step=128)
    log.close()
    assert tensorboard_log.read_scalars(tmp_path) == {
        "train/termination_rate": [(64, 0.25), (128, 0.0)],
        "train/critic_loss": [(64, 3.0)],
        "train/episode_return": [(128, 12.5)],
        "eval/eval_return": [(128, 100.0)],
        "eval/lambda_star": [(128, 0.5)],
    }


def test_time_based_evaluations_wait_for_the_sweep_and_chunk_based_ones_do_not():
    """With eval_every_s, training goes on while the sweep (or the baseline) compiles and
    the first evaluation comes once both are ready; eval_every_chunks keeps its steps."""
    by_time = types.SimpleNamespace(eval_every_chunks=0, eval_every_s=10.0)
    by_chunks = types.SimpleNamespace(eval_every_chunks=2, eval_every_s=0.0)
    compiled, baseline = concurrent.futures.Future(), concurrent.futures.Future()
    sweeps = types.SimpleNamespace(compiled=compiled, baseline=baseline)
    sweeps.ready = lambda: selection.Sweeps.ready(sweeps)
    evaluation = types.SimpleNamespace(last_wall=-math.inf, sweeps=sweeps, _pending=[])
    due = lambda chunks, wall, run: selection.PaperEvaluation.due(evaluation, chunks, wall, run)
    compiled.set_result("sweep")
    assert not due(1, 50.0, by_time)  # the baseline is still running
    assert due(2, 50.0, by_chunks) and not due(1, 50.0, by_chunks)
    baseline.set_result("baseline")
    assert due(1, 50.0, by_time)
    evaluation.last_wall = 45.0
    assert not due(1, 50.0, by_time) and due(1, 55.0, by_time)
    evaluation._pending = ["an evaluation still running on the host"]
    assert not due(1, 55.0, by_time) and due(2, 55.0, by_chunks)  # by chunks, start() waits for it


def test_the_sweeps_compile_after_the_training_chunk():
    chunk_compiled = concurrent.futures.Future()
    started = []
    sweep = background.in_background(background.after(chunk_compiled, lambda: started.append("sweep") or "compiled"))
    assert not sweep.done() and not concurrent.futures.wait([sweep], timeout=0.3).done
    assert started == []
    chunk_compiled.set_exception(RuntimeError("the chunk failed"))  # its waiter reports it; the sweep goes on
    assert sweep.result(timeout=10) == "compiled" and started == ["sweep"]
