"""lehpa_mjx.infra.timeline: a process's age from /proc, and marks from background threads."""

import concurrent.futures
import subprocess
import sys
import textwrap

from lehpa_mjx.infra import timeline as timeline_lib


def test_process_age_counts_from_the_process_start():
    # A fresh interpreter that sleeps before it loads the module (on its own, without the
    # package's jax import): its age includes the sleep, which an import-time origin misses.
    code = textwrap.dedent(
        f"""
        import importlib.util, time
        time.sleep(0.6)
        spec = importlib.util.spec_from_file_location("t", {timeline_lib.__file__!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        print(module.process_age_s())
        """
    )
    age = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert 0.6 <= age < 5.0


def test_marks_from_futures_and_their_failures(tmp_path):
    timeline = timeline_lib.Timeline()
    timeline.mark("start", detail=1)
    done, failed = concurrent.futures.Future(), concurrent.futures.Future()
    timeline.mark_when_done(done, "compiled")
    timeline.mark_when_done(failed, "baseline")
    failed.set_exception(RuntimeError("no"))
    done.set_result(None)
    events = timeline.events
    assert [e["event"] for e in events] == ["start", "baseline (failed)", "compiled"]
    assert events[0]["detail"] == 1 and events[0]["s"] <= events[1]["s"] <= events[2]["s"]
    timeline.write(tmp_path / "timeline.json")
    assert '"baseline (failed)"' in (tmp_path / "timeline.json").read_text()


def test_a_runs_timeline_begins_with_the_start_up_marks(monkeypatch):
    monkeypatch.setattr(timeline_lib, "_STARTUP", [])
    timeline_lib.mark_startup("imported")
    run, plain = timeline_lib.Timeline(startup=True), timeline_lib.Timeline()
    run.mark("run clock started")
    assert [e["event"] for e in run.events] == ["imported", "run clock started"]
    assert plain.events == []
