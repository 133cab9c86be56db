"""The run's small files and log lines that evoctl writes around Orbax: strict JSON, and Orbax's notices of a
step's damaged or missing metadata, given once per file as a warning."""

import csv
import json
import logging
import math

import numpy as np
import pytest

from evoctl import checkpoint
from evoctl.train import METRIC_COLUMNS, MetricsLog


def test_json_files_are_strict_with_null_for_every_non_finite_number(tmp_path):
    path = tmp_path / "summary.json"
    data = {"nan": math.nan, "inf": [math.inf, 1.5], "f32": np.float32("nan"), "i": np.int64(3), "ok": 2.0}
    checkpoint.write_json(path, data)

    def refuse(name):
        raise AssertionError(f"{path} holds {name}, which is not JSON")

    assert json.loads(path.read_text(), parse_constant=refuse) == {
        "nan": None,
        "inf": [None, 1.5],
        "f32": None,
        "i": 3,
        "ok": 2.0,
    }
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # through a temporary file, renamed


def test_orbax_metadata_notices_come_once_per_file_as_a_warning(caplog):
    """Orbax logs a step's unparsable _CHECKPOINT_METADATA at ERROR every time it lists the steps: once per
    file here, as a warning naming the whole path (spaces and all)."""
    absl = logging.getLogger("absl")
    damaged = "/runs/My Runs/a, b/checkpoints/2/_CHECKPOINT_METADATA"
    missing = "/runs/My Runs/a, b/checkpoints/3/_CHECKPOINT_METADATA"
    with caplog.at_level(logging.INFO, logger="absl"):
        for _ in range(3):
            absl.error("Failed to json parse Metadata file: %s, file content: garbage\n, error: x", damaged)
            absl.warning("Metadata file does not exist: %s", missing)
        absl.error("another error")
    notices = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert notices == [
        ("WARNING", f"{damaged} is unreadable (Orbax's record of the save, not its data)"),
        ("WARNING", f"{missing} is missing (Orbax's record of the save, not its data)"),
        ("ERROR", "another error"),
    ]


def test_a_resumed_metrics_csv_of_an_older_evoctl_keeps_its_rows_under_todays_columns(tmp_path):
    """A run whose metrics.csv predates a column (includes_compile) resumes: its rows of the sections kept are
    rewritten under METRIC_COLUMNS, the new column empty, and the resumed rows append below them."""
    older = [c for c in METRIC_COLUMNS if c != "includes_compile"]
    row = lambda section: (
        {c: "" for c in older} | {"phase": "ppo", "section": str(section), "sim_steps": "10"}
    )
    with (tmp_path / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, older)
        writer.writeheader()
        writer.writerows([row(0), row(1)])
    log = MetricsLog(tmp_path, keep_sections_below=1)
    log.write([{"phase": "ppo", "section": 1, "sim_steps": 20, "includes_compile": 1}])
    log.close()
    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == METRIC_COLUMNS
    assert [(r["section"], r["sim_steps"], r["includes_compile"]) for r in rows] == [
        ("0", "10", ""),
        ("1", "20", "1"),
    ]


@pytest.mark.parametrize("cut", ["pp", "ppo,1", "ppo,12,"])
def test_a_metrics_row_cut_short_by_a_kill_is_dropped_on_resume(tmp_path, cut):
    """A SIGKILL while a chunk's rows were appended can leave the last line cut anywhere: the resume drops it
    (it is of a section being redone; `ppo,1` of section 12's row is no row of section 1), keeps the others,
    and rewrites the file whole through a temporary one."""
    row = lambda section: {c: "" for c in METRIC_COLUMNS} | {"phase": "ppo", "section": str(section)}
    path = tmp_path / "metrics.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, METRIC_COLUMNS)
        writer.writeheader()
        writer.writerows([row(k) for k in range(12)])
    path.write_text(path.read_text() + cut)
    MetricsLog(tmp_path, keep_sections_below=12).close()
    with path.open() as f:
        assert [r["section"] for r in csv.DictReader(f)] == [str(k) for k in range(12)]
    assert path.read_text().endswith("\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv", "tb"]  # no temporary file left


def test_versions_json_records_the_commit_the_process_started_with(monkeypatch):
    """A sweep's jobs share one process, so each records the code it loaded: git is asked once a process,
    and a commit made in the checkout during the sweep does not reach its later jobs' versions.json."""
    from evoctl import train

    first = train.environment_info()
    monkeypatch.setattr(train.subprocess, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError(a)))
    later = train.environment_info()  # git would fail the test if it were asked again
    assert (later["git_commit"], later["git_dirty"]) == (first["git_commit"], first["git_dirty"])
    assert first["git_commit"] is None or len(first["git_commit"]) == 40


def test_versions_json_records_the_settings_that_change_numbers(monkeypatch):
    """XLA_FLAGS decides whether a GPU run is reproducible (--xla_gpu_deterministic_ops): a run records it,
    with JAX's and evoctl's settings, and nothing else of the environment."""
    from evoctl import train

    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")
    monkeypatch.setenv("SECRET_TOKEN", "not recorded")
    info = train.environment_info()
    assert info["environment"]["XLA_FLAGS"] == "--xla_gpu_deterministic_ops=true"
    assert info["environment"]["JAX_PLATFORMS"] == "cpu"  # conftest's
    assert all(k.startswith(("XLA_", "JAX_", "CUDA_VISIBLE_DEVICES", "EVOCTL_")) for k in info["environment"])
    assert info["device_kind"] == "cpu"


def test_orbaxs_notice_of_a_save_waiting_for_the_last_is_muted():
    """Orbax counts evoctl's own wait for each save as the next save's wait, and advises "checkpointing less
    frequently": no advice a run can act on."""
    record = lambda msg, *args: logging.LogRecord("absl", logging.WARNING, "", 0, msg, args, None)
    wait = "Waiting for previous save to complete took %f seconds. If this number is high, consider"
    assert not checkpoint._not_save_wait_notice(record(wait, 1.08))
    assert checkpoint._not_save_wait_notice(record("Finished saving checkpoint %d", 2))


def test_a_stop_line_goes_to_the_log_files_alone_and_never_waits_on_a_held_one(tmp_path, capsys):
    import threading
    import time

    from evoctl.train import log_to_files

    held, free = (logging.FileHandler(tmp_path / name, delay=True) for name in ("held.log", "free.log"))
    root = logging.getLogger()
    root.addHandler(held), root.addHandler(free)
    taken, done = threading.Event(), threading.Event()

    def hold():
        with held.lock:
            taken.set()
            done.wait(30)

    holder = threading.Thread(target=hold)
    holder.start()
    try:
        taken.wait(30)
        start = time.monotonic()
        log_to_files("evoctl train: interrupted after checkpoint 1")
        assert time.monotonic() - start < 5  # the held one passed over after a second
    finally:
        done.set()
        holder.join()
        for handler in (held, free):
            root.removeHandler(handler)
            handler.close()
    assert (tmp_path / "free.log").read_text() == "evoctl train: interrupted after checkpoint 1\n"
    assert not (tmp_path / "held.log").exists()
    assert capsys.readouterr().out == ""  # not the console's


def test_an_installed_copy_inside_another_checkout_records_no_commit(tmp_path):
    """evoctl installed (not editable) into a virtualenv that sits in some other git checkout: that
    checkout's commit is not evoctl's, so versions.json records none."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    import evoctl

    other = tmp_path / "project"
    site = other / ".venv" / "site"
    source = Path(evoctl.__file__).parent
    shutil.copytree(source, site / "evoctl", ignore=shutil.ignore_patterns("__pycache__"))
    git = ["git", "-C", str(other), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    (other / "README").write_text("another project\n")
    subprocess.run([*git, "add", "README"], check=True)
    subprocess.run([*git, "commit", "-qm", "x"], check=True)
    script = "from evoctl.train import _source_commit; print('REPORT', _source_commit())"
    result = subprocess.run(
        [sys.executable, "-c", script],
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(site), "JAX_PLATFORMS": "cpu", "HOME": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "REPORT (None, None)" in result.stdout


def test_an_episode_cache_cut_short_is_started_anew(tmp_path, caplog):
    """evoctl writes episode_cache.csv whole (temp file, fsync, rename): one whose last line is cut short
    was damaged since (a partial copy), and a number cut inside it would read as another; it is dropped,
    not read."""
    import pandas as pd

    from evoctl.episode_cache import CACHE_FILE, COLUMNS, EpisodeCache

    row = {name: "x" for name in COLUMNS} | {"episode": 0, "return": -370.4453430175781, "violations": 0.0}
    checkpoint.write_csv(tmp_path / CACHE_FILE, pd.DataFrame([row], columns=list(COLUMNS)))
    assert len(EpisodeCache(tmp_path).frame) == 1
    text = (tmp_path / CACHE_FILE).read_text()
    (tmp_path / CACHE_FILE).write_text(text[: text.index("-370.4") + len("-370.4")])  # cut in a number
    with caplog.at_level(logging.WARNING):
        assert EpisodeCache(tmp_path).frame.empty
    assert "its last line is cut short" in caplog.text and "starting it anew" in caplog.text
