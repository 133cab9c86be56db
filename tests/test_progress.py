"""The progress line: the ETA leaves out compiling chunks and says when it is still rough."""

import logging

from evoctl.progress import ProgressReporter


class Clock:
    """A clock the test moves: update() reads it as the wall time at the end of each chunk."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_eta_leaves_out_each_phases_first_chunk_and_is_rough_until_every_phase_is_timed(caplog):
    caplog.set_level(logging.INFO, logger="evoctl.progress")
    clock = Clock()
    progress = ProgressReporter({"ppo": 400, "pgpe": 600}, title="t", sections=2, clock=clock)
    for sim, phase, section, value, steps, seconds in [
        (100, "ppo", 0, float("nan"), 100, 50.0),  # compiling: 50 s
        (300, "pgpe", 0, 1.0, 200, 50.0),  # compiling
        (400, "ppo", 1, 2.0, 100, 1.0),  # 100 steps/s
        (600, "pgpe", 1, 2.0, 200, 1.0),  # 200 steps/s
    ]:
        clock.now += seconds  # nothing between the chunks
        progress.update(sim, phase, section, value, steps=steps, seconds=seconds)
    lines = [r.getMessage() for r in caplog.records]
    assert "ppo s1/2 return n/a" in lines[0] and "(incl. compile)" in lines[0]  # section index 0: 1 of 2
    assert " 2 sim steps/s" in lines[0] and " 200 sim steps/s" in lines[3]  # not "0.0k"
    assert "pgpe s2/2 fitness 2.000" in lines[3]
    assert lines[0].endswith("ETA after compilation") and lines[1].endswith("ETA after compilation")
    assert lines[2].endswith("ETA ~6 s")  # PPO's 200 steps left at 100/s, and PGPE's 400 at that rate too
    assert lines[3].endswith("ETA 3 s")  # 200 PPO steps at 100/s, 200 PGPE steps at 200/s


def test_eta_weighs_each_phase_by_its_own_steps_left_and_counts_the_time_between_chunks(caplog):
    caplog.set_level(logging.INFO, logger="evoctl.progress")
    clock = Clock()
    progress = ProgressReporter({"ppo": 4000, "pgpe": 40000}, done=1000, title="t", clock=clock)
    # compiled ahead, so timed: PPO 100 steps/s, PGPE 10,000 steps/s, 2 s outside the chunks before each
    clock.now = 10.0
    progress.update(2000, "ppo", 0, 1.0, steps=1000, seconds=10.0, compiled=True)
    clock.now += 2.0 + 1.0
    progress.update(12000, "pgpe", 0, 1.0, steps=10000, seconds=1.0, compiled=True)
    lines = [r.getMessage() for r in caplog.records]
    assert " 100 sim steps/s" in lines[0] and " 10.0k sim steps/s" in lines[1]
    assert lines[0].endswith("ETA ~430 s")  # 3000 PPO and 40,000 PGPE steps, all at PPO's 100/s
    assert lines[1].endswith("ETA 40 s")  # 3000/100 + 30,000/10,000 s, and 33,000 steps at 2 s a 10,000
    clock.now += 2.0 + 30.0
    progress.update(15000, "ppo", 1, 1.0, steps=3000, seconds=30.0, compiled=True)
    clock.now += 2.0 + 3.0
    progress.update(45000, "pgpe", 1, 1.0, steps=30000, seconds=3.0, compiled=True)
    lines = [r.getMessage() for r in caplog.records]
    assert "100.0%" in lines[3] and lines[3].endswith("ETA 0 s, then the final evaluation")


def test_a_first_chunk_compiled_ahead_is_timed(caplog):
    caplog.set_level(logging.INFO, logger="evoctl.progress")
    clock = Clock()
    progress = ProgressReporter({"pgpe": 1000}, title="t", clock=clock)
    clock.now = 2.0
    progress.update(200, "pgpe", 0, 1.0, steps=200, seconds=2.0, compiled=True)  # no compilation in it
    line = caplog.records[0].getMessage()
    assert "(incl. compile)" not in line and line.endswith("ETA 8 s")  # 800 left at 100 steps/s


def test_on_a_terminal_the_log_prints_through_the_bar_and_gets_its_stream_back(monkeypatch):
    """Hydra's console handler holds the stream it was made with: while the bar runs, its lines go through
    rich's proxy (above the bar), which would otherwise draw over them."""
    import sys

    handler = logging.StreamHandler(sys.stderr)
    file_handler = logging.FileHandler("/dev/null", delay=True)
    root = logging.getLogger()
    root.addHandler(handler)
    root.addHandler(file_handler)
    try:
        before = handler.stream
        with ProgressReporter({"ppo": 10}, title="t", terminal=True):
            assert sys.stderr is not before and handler.stream is sys.stderr  # rich's proxy
            assert file_handler.stream is None  # a file stays a file
        assert handler.stream is before and sys.stderr is before
    finally:
        root.removeHandler(handler)
        root.removeHandler(file_handler)
    # FORCE_COLOR (rich's "a terminal") with stderr not one: no bar, nothing redirected
    monkeypatch.setenv("FORCE_COLOR", "1")
    with ProgressReporter({"ppo": 10}, title="t") as progress:
        assert progress._progress.disable and sys.stderr is before


def test_a_phase_says_whether_its_first_call_ran_it_compiled_ahead():
    import jax
    import jax.numpy as jnp

    from evoctl.train import _CompiledAhead

    double = jax.jit(lambda x: 2 * x)
    x = jnp.ones(3)
    ahead = _CompiledAhead()
    ready = ahead.add("ready", lambda: double.lower(x), double)
    failing = ahead.add("failing", lambda: double.lower(object()), double)  # lowering fails: the fallback
    ahead.close()
    ahead._thread.join()  # both compiled (or failed) before their first calls
    assert float(ready(x)[0]) == 2.0 and ready.compiled_before_first_call()
    assert float(failing(x)[0]) == 2.0 and not failing.compiled_before_first_call()
