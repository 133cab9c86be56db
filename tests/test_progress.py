"""The progress line: the ETA leaves out compiling chunks and says when it is still rough."""

import logging

from evoctl.progress import ProgressReporter


def test_eta_leaves_out_each_phases_first_chunk_and_is_rough_until_every_phase_is_timed(caplog):
    caplog.set_level(logging.INFO, logger="evoctl.progress")
    progress = ProgressReporter(1000, title="t", phases=("ppo", "pgpe"), sections=2)
    progress.update(100, "ppo", 0, float("nan"), steps=100, seconds=50.0)  # compiling: 50 s
    progress.update(300, "pgpe", 0, 1.0, steps=200, seconds=50.0)  # compiling
    progress.update(400, "ppo", 1, 2.0, steps=100, seconds=1.0)  # 100 steps/s
    progress.update(600, "pgpe", 1, 2.0, steps=200, seconds=1.0)  # 200 steps/s
    lines = [r.getMessage() for r in caplog.records]
    assert "ppo s1/2 return n/a" in lines[0] and "(incl. compile)" in lines[0]  # section index 0: 1 of 2
    assert "pgpe s2/2 fitness 2.000" in lines[3]
    assert lines[0].endswith("ETA after compilation") and lines[1].endswith("ETA after compilation")
    assert lines[2].endswith("ETA ~6 s")  # 600 steps left at 100/s, PGPE not timed yet
    assert lines[3].endswith("ETA 3 s")  # 400 left at 300 steps / 2 s


def test_a_first_chunk_compiled_ahead_is_timed(caplog):
    caplog.set_level(logging.INFO, logger="evoctl.progress")
    progress = ProgressReporter(1000, title="t", phases=("pgpe",))
    progress.update(200, "pgpe", 0, 1.0, steps=200, seconds=2.0, compiled=True)  # no compilation in it
    line = caplog.records[0].getMessage()
    assert "(incl. compile)" not in line and line.endswith("ETA 8 s")  # 800 left at 100 steps/s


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
