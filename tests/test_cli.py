"""The `evoctl` entry point: envs table, help, unknown commands."""

from evoctl_cli import run_evoctl

from evoctl.envs import env_names

evoctl = run_evoctl


def test_envs_lists_every_env_with_sizes_and_gains():
    result = evoctl("envs")
    assert result.returncode == 0, result.stderr
    lines = {line.split("│")[1].strip(): line for line in result.stdout.splitlines() if line.count("│") > 5}
    assert set(env_names()) <= set(lines)
    reacher1d = [cell.strip() for cell in lines["reacher1d"].split("│")[1:-1]]
    assert reacher1d[:6] == ["reacher1d", "7", "1", "0.002", "16", "1000"]
    assert float(reacher1d[6]) > 0  # Kd
    assert len(lines["ant"].split("│")[7].split()) == 8  # one Kd per actuated joint


def test_unknown_command_lists_the_valid_ones():
    result = evoctl("trian")
    assert result.returncode != 0 and "valid: train, eval, envs" in result.stderr
    bare = evoctl()
    assert bare.returncode != 0 and "usage: evoctl <command>" in bare.stderr
    helped = evoctl("--help")
    assert helped.returncode == 0 and "usage: evoctl <command>" in helped.stdout


def test_train_prints_the_composed_config():
    result = evoctl("train", "env=ant", "lowlevel=pd", "--cfg", "job")
    assert result.returncode == 0, result.stderr
    assert (
        "name: ant" in result.stdout
        and "pop_size: 512" in result.stdout
        and "hl_steps: 1000000" in result.stdout
    )
