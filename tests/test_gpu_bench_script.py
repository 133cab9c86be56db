"""scripts/gpu_bench.sh, dry-run on the CPU at test sizes: the device call it is written for is scarce, so
every step must run there the first time, and $OUT must hold at most the 8 files the device machine returns.

Its own file: `make test` hands files to its two workers, and this one takes minutes.
"""

import tarfile

from evoctl_cli import run_gpu_script


def test_gpu_bench_runs_every_step_and_returns_few_files(tmp_path):
    """Every step of scripts/gpu_bench.sh at test sizes (the triton step needs a GPU and is skipped)."""
    out = tmp_path / "out"
    proc = run_gpu_script(
        "gpu_bench.sh",
        tmp_path,
        timeout=1000,
        ENV="reacher1d",
        BENCH_ARGS="--smoke",
        TRAIN_ARGS="budget=smoke",
        BUDGET_S="900",
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for step in ("bench", "train_cold", "bench_variants", "bench_pd", "train_warm"):
        assert f"{step}: rc 0" in proc.stdout, proc.stdout
    assert "bench_triton" not in proc.stdout
    returned = sorted(p.name for p in out.iterdir())
    assert len(returned) <= 8 and "gpu_bench.tgz" in returned, returned
    assert "bench_reacher1d_profile.md" in returned and "bench_reacher1d_variants.md" in returned
    steps = (out / "steps.txt").read_text()
    assert "bench: rc 0" in steps and "train_warm: rc 0" in steps and '"wall_s"' in steps
    variants = (out / "bench_reacher1d_variants.md").read_text()
    assert "unroll=2" in variants and "start_pool=false" in variants
    with tarfile.open(out / "gpu_bench.tgz") as tgz:
        names = tgz.getnames()
    assert "./runs/reacher1d-mlp-seed0/summary.json" in names and "./bench_reacher1d.json" in names
    assert not any("checkpoints" in name or "_trace" in name for name in names)
