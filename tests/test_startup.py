"""Start-up behaviour of every command: no import noise, the compilation cache; importing
the package sets nothing up."""

import ast
import json
import os
import subprocess
import sys
import time

import pytest

from lehpa_mjx.infra import compile_cache, paths, runtime
from lehpa_mjx.sim import constants

CONFIGURED = "from lehpa_mjx.infra import runtime; runtime.configure(); "  # what a command does first


def _python(args, tmp_path, **env):
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, cwd=tmp_path, env={**os.environ, **env}, timeout=300
    )


def test_help_prints_usage_and_nothing_else(tmp_path):
    """mjx's "Failed to import warp" lines (stdout) and any banner stay out of --help."""
    out = _python(["-m", "lehpa_mjx.eval", "--help"], tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage:")
    assert "warp" not in out.stdout.lower() and out.stderr == ""


def test_importing_the_package_sets_nothing_up(tmp_path):
    """The numpy reader of an export (and the runtime module) import neither jax nor mujoco,
    and change no setting of the process: only a command's runtime.configure() does."""
    code = (
        "import os, sys, lehpa_mjx.policy_numpy, lehpa_mjx.infra.runtime; "
        "assert 'jax' not in sys.modules and 'mujoco' not in sys.modules, 'imported'; "
        "print([k for k in ('XLA_FLAGS', 'MUJOCO_GL', 'TF_CPP_MIN_LOG_LEVEL') if k in os.environ])"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MUJOCO_GL", "TF_CPP_MIN_LOG_LEVEL")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr)


def _command_modules() -> list:
    return [p for p in paths.PACKAGE_DIR.rglob("*.py") if "\ndef main(argv" in p.read_text()]


@pytest.mark.parametrize("path", _command_modules(), ids=lambda p: str(p.relative_to(paths.PACKAGE_DIR)))
def test_every_command_configures_the_process_before_jax_loads(path):
    """A command module calls runtime.configure() when it runs as __main__, above every
    import but the standard library's and runtime's own: jaxlib reads its log level and
    mujoco picks its GL backend when they load."""
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and "runtime.configure()" in ast.unparse(node) and "__main__" in ast.unparse(node):
            return
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            module = node.names[0].name if isinstance(node, ast.Import) else node.module
            assert module == "lehpa_mjx.infra" or module.split(".")[0] in sys.stdlib_module_names, ast.unparse(node)
    pytest.fail('no `if __name__ == "__main__": runtime.configure()`')


def test_xla_log_lines_are_off_unless_verbose(tmp_path):
    """XLA's C++ log below FATAL (its "Very slow compile?" banner is an ERROR line) is off by
    default, set before jaxlib loads; a level the user set is kept."""
    code = CONFIGURED + "import os, jax; print(os.environ['TF_CPP_MIN_LOG_LEVEL'])"
    env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL", "LEHPA_VERBOSE")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip() == "3", (out.stdout, out.stderr)
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**env, "TF_CPP_MIN_LOG_LEVEL": "1"},
        timeout=300,
    )
    assert out.stdout.strip() == "1", (out.stdout, out.stderr)


def test_rendering_is_headless_by_default(tmp_path):
    """A command picks mujoco's EGL backend unless MUJOCO_GL says otherwise: mujoco chooses
    when it is first imported."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = CONFIGURED + "import mujoco.rendering.classic.gl_context as g; print(g.GLContext.__module__)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip() == "mujoco.egl", (out.stdout, out.stderr)


def test_cache_directory_choice(monkeypatch, tmp_path):
    monkeypatch.setenv(compile_cache.ENV_VAR, "off")
    assert compile_cache.default_dir() is None
    monkeypatch.setenv(compile_cache.ENV_VAR, str(tmp_path / "cache"))
    assert compile_cache.default_dir() == tmp_path / "cache"
    monkeypatch.delenv(compile_cache.ENV_VAR)
    assert compile_cache.default_dir() == constants.REPO_DIR / ".jax_cache"  # a source checkout


def test_a_compiled_program_lands_in_the_cache(tmp_path):
    """A command turns the persistent cache on: a jitted program compiled in one process
    is written there (the next process loads it instead of compiling)."""
    cache = tmp_path / "cache"
    program = CONFIGURED + (
        "import jax, jax.numpy as jnp; "
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0); "
        "print(jax.config.jax_compilation_cache_dir); "
        "jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.ones(3)).block_until_ready()"
    )
    out = _python(["-c", program], tmp_path, **{compile_cache.ENV_VAR: str(cache)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(cache)
    assert any(cache.iterdir())
    off = _python(["-c", program], tmp_path, **{compile_cache.ENV_VAR: "off"})
    assert off.returncode == 0 and off.stdout.strip() in ("", "None")


def test_a_bad_config_is_one_line_and_exit_code_2(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"td3": {"num_envz": 3}}')
    out = _python(["-m", "lehpa_mjx.train", "--config", str(bad)], tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip().startswith("error: unknown TD3Config key(s) ['num_envz']")
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "args, says",
    [
        (["lehpa_mjx.export", "{tmp}/empty", "--out", "{tmp}/out"], "holds no policy"),
        (["lehpa_mjx.eval", "--policy", "{tmp}/missing", "--out", "{tmp}/out"], "no such file or directory"),
        (["lehpa_mjx.render", "--policy", "{tmp}/missing", "--out", "{tmp}/out.gif"], "no such file or directory"),
        (["lehpa_mjx.sim.passive", "--out", "{tmp}/a_file/passive"], "Not a directory"),
        (["lehpa_mjx.export", "{tmp}/empty", "--out", "{tmp}/out", "--verbose"], "holds no policy"),
    ],
    ids=["export", "eval", "render", "passive", "export-verbose"],
)
def test_an_input_error_is_one_line_and_exit_code_2(tmp_path, args, says):
    """A wrong path is one `error: ...` line on stderr and exit code 2 (lehpa_mjx.infra.cli), before
    anything compiles; --verbose prints the traceback above it."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("")
    out = _python(["-m", *(a.format(tmp=tmp_path) for a in args)], tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and says in lines[-1]
    if "--verbose" in args:
        assert lines[0] == "Traceback (most recent call last):"
    else:
        assert len(lines) == 1, out.stderr
        assert "warp" not in out.stdout.lower()


def test_ctrl_c_while_compiling_exits_at_once(tmp_path):
    """Ctrl-C during the first compile: a one-line message and exit code 130 within
    seconds (the landed code waited for the background sweep's compile, minutes on
    the CPU, and printed a traceback)."""
    import signal

    config = (
        '{"td3": {"num_envs": 4, "batch_size": 32, "buffer_capacity": 4096, "warmup_steps": 8, '
        '"actor_hidden": [32, 32], "critic_hidden": [32, 32]}, "run": {"chunk_iterations": 4}}'
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lehpa_mjx.experiment",
            "--config",
            config,
            "--seeds",
            "1",
            "--time-budget-s",
            "60",
            "--out",
            str(tmp_path / "run"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, compile_cache.ENV_VAR: "off"},
    )
    for line in proc.stdout:  # wait for the compile phase
        if line.startswith("compiling the training step"):
            break
    time.sleep(1.0)
    sent = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert time.perf_counter() - sent < 15
    assert proc.returncode == 130, err
    assert "nothing to save" in err and "Traceback" not in err
    # How far the cold start got is kept (the GPU run of 2026-12-21 stopped inside its compile).
    events = [e["event"] for e in json.loads((tmp_path / "run" / "timeline.json").read_text())["events"]]
    assert events[:4] == ["imported", "device up", "environment built", "run clock started"]
    assert events[-1] == "stopped (KeyboardInterrupt)"


@pytest.mark.parametrize(
    "error, code, says", [("RuntimeError('a bug')", 1, "RuntimeError: a bug"), ("ValueError('bad')", 2, "error: bad")]
)
def test_an_error_while_compiling_in_the_background_exits_at_once(tmp_path, error, code, says):
    """An exception while a background compile runs ends the process with its message and
    exit code, without the interpreter's shutdown (which can crash inside XLA: the GPU
    run of 2026-12-15 that lacked tensorboardX ended in a segmentation fault)."""
    script = (
        "import sys, time\n"
        "from lehpa_mjx.infra import background, cli\n"
        "def main(argv):\n"
        "    background.in_background(time.sleep, 60)\n"
        f"    raise {error}\n"
        "sys.exit(cli.run(main))\n"
    )
    out = _python(["-c", script], tmp_path)
    assert out.returncode == code, out.stderr
    assert says in out.stderr and "exiting without waiting for the compiles" in out.stderr


def test_an_input_error_in_process_ignores_earlier_background_work():
    """cli.run in a process where an earlier call's background work still runs (a test
    session): an input error returns its exit code and the process goes on."""
    import threading

    from lehpa_mjx.infra import background, cli

    release = threading.Event()
    background.in_background(release.wait, 60)

    def bad_input(argv):
        raise FileNotFoundError("no such policy")

    try:
        assert cli.run(bad_input, []) == cli.INPUT_ERROR_EXIT_CODE
    finally:
        release.set()


def test_ctrl_c_while_writing_results_is_deferred(capsys):
    """The results of a run are written whole (the GPU run of 2026-12-21 lost its results
    to a SIGINT while writing them)."""
    import signal

    from lehpa_mjx.infra import cli

    before = signal.getsignal(signal.SIGINT)
    with cli.interrupt_deferred("writing the results"):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)  # the handler runs between bytecodes of the main thread
        finished = True
    assert finished and signal.getsignal(signal.SIGINT) is before
    assert "interrupted while writing the results" in capsys.readouterr().err
    with pytest.raises(KeyboardInterrupt):  # and Ctrl-C works again after it
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)


def test_gpu_xla_flags_are_added_unless_the_caller_set_them():
    assert runtime.with_gpu_xla_flags("") == "--xla_gpu_enable_triton_gemm=false"
    assert (
        runtime.with_gpu_xla_flags("--xla_dump_to=/tmp/d") == "--xla_dump_to=/tmp/d --xla_gpu_enable_triton_gemm=false"
    )
    mine = "--xla_gpu_enable_triton_gemm=true --xla_dump_to=/tmp/d"
    assert runtime.with_gpu_xla_flags(mine) == mine
    assert "--xla_gpu_enable_triton_gemm" in os.environ["XLA_FLAGS"]  # set by configure() (tests/conftest.py)
