"""Bad input through the real CLI: a non-zero exit, one line naming the key or file and what is allowed, no
traceback (unless HYDRA_FULL_ERROR=1), and nothing half-written.

The table runs rl-train's console entry in this process (the same code path without a new interpreter per case);
a few cases also run as a real subprocess, where the exit code and the stderr stream are the process's own.
"""

from __future__ import annotations

import pytest

from rl_cli.commands.train import cli

from .conftest import REPO, TINY, run_cli, run_in_process

CASES = [
    # (overrides, text the one line must contain)
    (["algo=ppo"], "Available options in 'algo': ddpg, sac, td3"),
    (["algo=sac", "algo.target_noise=0.2"], "Key 'target_noise' not in 'SACConfig'"),
    (["algo=sac", "algo.policy_delay=2"], "algo.policy_delay"),
    (["algo=sac", "noise=gaussian"], "sac explores by sampling its own policy"),
    (["algo=sac", "noise=ou", "noise.sigma=0.3"], "noise=none"),
    (["algo=sac", "algo.init_alpha=0"], "algo.init_alpha=0"),
    (["algo=sac", "algo.log_std_min=3"], "algo.log_std_min"),
    (["algo=td3", "algo.lr_alpha=0.1"], "Key 'lr_alpha' not in 'TD3Config'"),
    (["noise=pink"], "noise/pink"),
    (["env=atari"], "env/atari"),
    (["algo.tauu=0.1"], "algo.tauu"),
    (["algo.tau=abc"], "algo.tau"),
    (["algo.batch_size=1.5"], "algo.batch_size"),
    (["network.activation=swish"], "expected one of [relu"),
    (["algo.lr_actor=0"], "algo.lr_actor=0"),
    (["algo.lr_critic=-0.001"], "algo.lr_critic"),
    (["algo.tau=0"], "in (0, 1]"),
    (["algo.tau=1.5"], "in (0, 1]"),
    (["algo.gamma=1.0"], "in [0, 1)"),
    (["algo.gamma=-0.1"], "algo.gamma"),
    (["algo.policy_delay=0"], "algo.policy_delay"),
    (["algo.n_critics=0"], "algo.n_critics"),
    (["total_steps=-10"], "total_steps"),
    (["learning_starts=-1"], "learning_starts"),
    (["algo.buffer_size=100", "algo.batch_size=128", "learning_starts=200"], "<= algo.buffer_size"),
    (["algo.batch_size=300"], "learning_starts=200"),
    (["env.id=NoSuchEnv-v9"], "NoSuchEnv-v9"),
    (["env.id=CartPole-v1"], "Discrete action space"),
    (["env.id=tests.unbounded_env:UnboundedAction-v0"], "unbounded action space"),
    (["resume=/no/such/run"], "resume=/no/such/run: no such file or directory"),
    (["eval.episodes=0"], "eval.episodes"),
    (["eval.every=0"], "eval.every"),
    (["device=cuda"], "device='cuda' is not available"),
    (["device=tpu"], "device"),
    (["env.num_envs=0"], "env.num_envs"),
    (["algo.utd=0"], "algo.utd"),
    (["network.hidden_sizes=[256,0]"], "network.hidden_sizes"),
    (["noise.sigma=-0.2"], "noise.sigma"),
    (["noise.decay_steps=100"], "noise.sigma_final and noise.decay_steps"),
    (["checkpoint.keep=0"], "checkpoint.keep"),
    (["algo.target_noise=-1"], "algo.target_noise"),
    (["seed=abc"], "seed"),
    (["algo.tau=[1"], "algo.tau=[1: no viable alternative"),
    (["seed=1)"], "seed=1): extraneous input ')'"),
    # a sweep job's directory (0_seed=0) given to resume=: Hydra's grammar needs the value quoted; say how
    (["resume=/sweep/0_seed=0"], """needs quotes inside the argument: 'resume="/sweep/0_seed=0"'"""),
    # values a check accepted once and that hung or crashed the run (issue 43)
    (["algo.n_step=1234567890123456789012"], "algo.n_step=1234567890123456789012 is not allowed: must be an integer "
                                             "in [1, algo.buffer_size (1000000)]"),
    (["algo.n_step=201"], "algo.n_step=201 is not allowed: must be <= 200, the length of Pendulum-v1's episodes"),
    (["algo=sac", "algo.n_step=100000000"], "algo.n_step=100000000 is not allowed"),
    (["threads=1000"], "threads=1000 is not allowed: must be an integer in [1, "),
    (["threads=0"], "threads=0 is not allowed"),
    (["update_schedule=epoch"], "update_schedule"),
    (["replay=prioritized"], "replay=prioritized: td3 sets no priorities"),
    (["algo=sac", "replay=prioritized"], "replay=prioritized: sac sets no priorities"),
    (["replay=lap"], "replay/lap"),
    (["update_schedule=episode", "env.num_envs=2"], "must be 1 with update_schedule=episode"),
    (["algo=td7", "update_schedule=step"], "algo.policy_checkpoints=true needs update_schedule=episode"),
    (["algo=td7", "algo.lap_alpha=2"], "algo.lap_alpha=2.0 is not allowed"),
    (["algo=td7", "algo.target_every=0"], "algo.target_every=0 is not allowed"),
    (["algo=td7", "network.hidden_sizes=[64,64]"], "network.hidden_sizes=[64, 64] is not read by algo=td7"),
]


def check_one_line(result, needle: str, run) -> None:
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and needle in lines[0], lines[0]
    assert "Traceback" not in result.stderr + result.stdout
    assert not (run / "checkpoints").exists()
    assert not (run / ".hydra").exists()  # a refused run leaves no record of itself


@pytest.mark.parametrize("args,needle", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_fails_with_one_clear_line(args, needle, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))  # tests.unbounded_env
    run = tmp_path / "run"
    check_one_line(run_in_process(cli, "rl-train", [*TINY, *args, f"hydra.run.dir={run}"]), needle, run)


@pytest.mark.parametrize("args", [["algo.tau=1.5"], ["resume=/no/such/run"], ["env.id=CartPole-v1"]])
def test_a_refused_run_leaves_no_directory_in_outputs(args, tmp_path, monkeypatch):
    """Hydra makes the default timestamped run directory before rl-train runs; a refused start (before torch, or
    after the env was probed) takes it away again, so typos do not pile up empty runs in outputs/runs/."""
    monkeypatch.chdir(tmp_path)
    result = run_in_process(cli, "rl-train", [*TINY, *args])
    assert result.returncode == 2, result.stderr
    assert list((tmp_path / "outputs" / "runs").iterdir()) == []
    named = tmp_path / "mine"
    assert run_in_process(cli, "rl-train", [*TINY, *args, f"hydra.run.dir={named}"]).returncode == 2
    assert named.is_dir()  # a directory the user named stays


@pytest.mark.parametrize("index", [0, 10, 21, 25])
def test_bad_input_in_a_real_process(index, tmp_path):
    args, needle = CASES[index]
    run = tmp_path / "run"
    result = run_cli([*TINY, *args, f"hydra.run.dir={run}"], cwd=tmp_path, env={"PYTHONPATH": str(REPO)})
    assert result.returncode == 2
    check_one_line(result, needle, run)


def test_full_error_shows_the_traceback(tmp_path):
    result = run_cli([*TINY, "algo.tau=2", f"hydra.run.dir={tmp_path}"], cwd=tmp_path, env={"HYDRA_FULL_ERROR": "1"})
    assert result.returncode != 0 and "Traceback" in result.stderr


def test_a_config_file_that_is_not_yaml_names_its_file_and_line(tmp_path):
    (tmp_path / "mine.yaml").write_text("defaults:\n  - train\nseed: [1\n")
    result = run_cli(["--config-path", str(tmp_path), "--config-name", "mine"], cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'mine.yaml'}:4:1: not valid YAML (while parsing a flow sequence expected ',' or ']', "
        "but got '<stream end>')"]


@pytest.mark.parametrize("where", ["under_a_file", "name_too_long"])
def test_a_run_directory_that_cannot_be_made_exits_2_naming_it(where, tmp_path):
    """Like an existing run directory that cannot be written, one Hydra cannot create is a run-directory problem."""
    (tmp_path / "a_file").write_text("")
    run_dir = tmp_path / "a_file" / "run" if where == "under_a_file" else tmp_path / ("x" * 300)
    result = run_cli([*TINY, f"hydra.run.dir={run_dir}"], cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: hydra.run.dir={run_dir}: cannot create it ("), lines
    assert "Traceback" not in result.stderr


def test_a_long_error_line_is_shortened_at_a_word_not_cut_mid_sentence():
    from rl_cli.errors import first_line

    long = "Error(s) in loading state_dict for Actor: " + " ".join(f"size mismatch for l{i}.weight" for i in range(20))
    short = first_line(RuntimeError(long + "\nsecond line"), 120)
    assert short.endswith(" ...") and len(short) <= 124 and long.startswith(short[:-4])
    assert long[len(short) - 4] == " "  # the cut falls between two words
    assert first_line(ValueError("one line\nmore")) == "one line" and first_line(KeyError()) == "KeyError"


def test_a_sweep_with_cfg_is_a_usage_line(tmp_path):
    """Hydra refuses -m with --cfg; that was an "unexpected ValueError", exit 1."""
    result = run_in_process(cli, "rl-train", ["-m", "seed=0,1", "env=pendulum", "--cfg", "job"])
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: Only one of --run, --multirun, --cfg") and "without -m" in lines[0]
