"""The run's small files and log lines that evoctl writes around Orbax: strict JSON, and Orbax's notices of a
step's damaged or missing metadata, given once per file as a warning."""

import json
import logging
import math

import numpy as np

from evoctl import checkpoint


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
    assert not path.with_suffix(".json.tmp").exists()  # written through a temporary file, renamed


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
