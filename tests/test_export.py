"""rl-export and rl_cli.load_policy on real trained runs: the exported file (run by onnxruntime, or loaded back with
torch.jit.load) gives rl-eval's actions and, replayed in the env, rl-eval's returns."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import rl_cli
from rl_cli.deployment.policy import rescale_constants
from rl_cli.rundir.checkpoint import load_validated
from rl_cli.training.build import build_policy
from rl_cli.training.envs import make_env

from .asym_env import HIGH, LOW
from .conftest import REPO, algo_options, eval_cli, export_cli, narrow, run_cli, train_cli

ENV_ID = "tests.asym_env:AsymmetricBounds-v0"
RUN = ["env=pendulum", f"env.id={ENV_ID}", "total_steps=300", "learning_starts=100", "algo.batch_size=32",
       "eval.every=300", "eval.episodes=2", "log.every=100", "checkpoint.every=300", "log.progress=false",
       "threads=1"]  # and each algorithm's networks 32 wide (narrow)
# two cases in make test-fast, all six in make test
FAST = {("td3", True), ("sac", False)}
CASES = [pytest.param(algo, norm, marks=() if (algo, norm) in FAST else pytest.mark.slow)
         for algo in algo_options() for norm in (False, True)]
RL_EXPORT = Path(sys.executable).parent / "rl-export"


@pytest.fixture(scope="module", autouse=True)
def importable_test_envs():
    with pytest.MonkeyPatch.context() as patch:  # the runs' env.id names tests.asym_env
        patch.syspath_prepend(str(REPO))
        yield


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[tuple[str, bool], Path]:
    """One short run per algorithm, with and without observation normalisation, trained on first use."""
    made: dict[tuple[str, bool], Path] = {}

    def get(algo: str, norm: bool) -> Path:
        if (algo, norm) not in made:
            run = tmp_path_factory.mktemp(f"{algo}_{norm}") / "run"
            noise = ["noise=none"] if algo == "sac" else []
            result = train_cli(*RUN, f"algo={algo}", *narrow(algo, 32), f"algo.obs_norm={str(norm).lower()}", *noise,
                               f"hydra.run.dir={run}")
            assert result.returncode == 0, result.stderr[-2000:]
            made[(algo, norm)] = run
        return made[(algo, norm)]

    return get  # type: ignore[return-value]


def observations(n: int = 1000) -> np.ndarray:
    """Observations around where the env puts them, and well outside (the normaliser's clip included)."""
    rng = np.random.default_rng(1)
    centre, scale = np.array([5.0, -3.0, 0.0, 20.0]), np.array([1.0, 0.2, 4.0, 7.0])
    obs = centre + scale * rng.normal(0.0, 1.0, (n, 4)) * rng.choice([1.0, 3.0, 30.0], (n, 1))
    return obs.astype(np.float32)


def rl_eval_actions(checkpoint: Path, obs: np.ndarray) -> np.ndarray:
    """What rl-eval's policy does with each observation: the agent it builds, then make_env's RescaleAction."""
    state = load_validated(checkpoint)
    env = make_env(ENV_ID)
    agent = build_policy(state["config"], state["agent"], 4, 3, "cpu")
    actions = agent.act(torch.as_tensor(obs)).numpy()
    return np.stack([env.action(a) for a in actions])  # the wrapper's own rescale, action by action


def export(run: Path, fmt: str, out: Path) -> dict:
    result = export_cli(f"run={run}", f"format={fmt}", f"out={out}")
    assert result.returncode == 0, result.stderr
    assert f"policy: {out}" in result.stdout
    return json.loads(Path(f"{out}.json").read_text())


@pytest.mark.parametrize("algo,norm", CASES)
def test_exported_policy_gives_rl_evals_actions(runs, algo, norm, tmp_path):
    run = runs(algo, norm)
    obs = observations()
    expected = rl_eval_actions(run / "checkpoints" / "last.pt", obs)
    assert np.all(expected >= LOW - 1e-6) and np.all(expected <= HIGH + 1e-6)
    assert expected[:, 2].max() < -1.0  # env actions, not the agent's [-1, 1] ones

    meta = export(run, "onnx", tmp_path / "policy.onnx")
    import onnxruntime  # here, not at collection (a second of each xdist worker's start)

    session = onnxruntime.InferenceSession(str(tmp_path / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["obs"] and [o.name for o in session.get_outputs()] == ["action"]
    onnx_actions = session.run(["action"], {"obs": obs})[0]
    onnx_diff = float(np.abs(onnx_actions - expected).max())
    assert onnx_diff <= 1e-5
    for rows in (slice(0, 1), slice(3, 10)):  # the batch axis is dynamic
        assert np.abs(session.run(["action"], {"obs": obs[rows]})[0] - expected[rows]).max() <= 1e-5

    export(run, "torchscript", tmp_path / "policy.pt")
    loaded = torch.jit.load(str(tmp_path / "policy.pt"))
    with torch.inference_mode():
        ts_actions = loaded(torch.from_numpy(obs)).numpy()
        ts_single = loaded(torch.from_numpy(obs[:1])).numpy()
    ts_diff = float(np.abs(ts_actions - expected).max())
    assert ts_diff <= 1e-5 and np.abs(ts_single - expected[:1]).max() <= 1e-5

    policy = rl_cli.load_policy(run)
    assert np.array_equal(policy(obs), expected)
    single = rl_eval_actions(run / "checkpoints" / "last.pt", obs[:1])[0]  # a batch of one, as rl-eval steps
    assert policy(obs[0]).shape == (3,) and np.array_equal(policy(obs[0]), single)
    with pytest.raises(ValueError, match=r"observation of shape \(3,\): expected \(4,\) or \(batch, 4\)"):
        policy(obs[0, :3])
    print(f"\n{algo} obs_norm={norm}: max abs diff onnxruntime {onnx_diff:.3g}, torchscript {ts_diff:.3g}, "
          "load_policy 0")

    state = load_validated(run / "checkpoints" / "last.pt")
    assert meta["algo"] == algo and meta["env"] == ENV_ID and meta["obs_norm"] is norm
    assert meta["step"] == 300 and meta["eval_step"] == 300
    assert meta["eval_return"] == state["loop"]["final_return"]
    assert meta["obs_shape"] == [4] and meta["obs_low"] == [None] * 4  # unbounded: JSON has no infinity
    assert meta["action_shape"] == [3] and meta["action_low"] == LOW.tolist() and meta["action_high"] == HIGH.tolist()


def replay(act, episodes: int, seed: int) -> list[float]:
    """Play episodes in the raw env (no rl_cli wrapper): the exported file's actions go to the env as they are."""
    env = gym.make(ENV_ID)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(np.asarray(obs, np.float32)[None])[0])
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


@pytest.mark.parametrize("algo,norm", [("td3", True), ("sac", False)])
def test_replayed_export_reproduces_rl_evals_returns(runs, algo, norm, tmp_path):
    run = runs(algo, norm)
    scored = eval_cli(f"run={run}", "episodes=3", "seed=5", f"out={tmp_path / 'score.json'}")
    assert scored.returncode == 0, scored.stderr
    returns = json.loads((tmp_path / "score.json").read_text())["returns"]
    export(run, "onnx", tmp_path / "p.onnx")
    export(run, "torchscript", tmp_path / "p.pt")
    import onnxruntime

    session = onnxruntime.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    loaded = torch.jit.load(str(tmp_path / "p.pt"))
    ts_returns = replay(lambda o: loaded(torch.from_numpy(o)).detach().numpy(), 3, 5)
    onnx_returns = replay(lambda o: session.run(["action"], {"obs": o})[0], 3, 5)
    assert ts_returns == returns
    assert onnx_returns == pytest.approx(returns, rel=1e-6, abs=1e-6)
    assert replay(rl_cli.load_policy(run), 3, 5) == returns  # load_policy takes a batch of one too


@pytest.mark.parametrize("low,high", [(LOW, HIGH), ([-2.0], [2.0]), ([0.0, -1e-3], [1e-3, 1e4])])
def test_baked_rescale_is_gymnasiums_rescale_action(low, high):
    box = gym.spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)
    wrapper = gym.wrappers.RescaleAction(_BoxEnv(box), -np.ones(box.shape, np.float32), np.ones(box.shape, np.float32))
    gradient, intercept = rescale_constants(box)
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.uniform(-1, 1, (500, box.shape[0])), -np.ones((1, box.shape[0])),
                              np.ones((1, box.shape[0]))]).astype(np.float32)
    ours = (torch.from_numpy(actions) - torch.from_numpy(intercept)) / torch.from_numpy(gradient)
    assert np.array_equal(ours.numpy(), np.stack([wrapper.action(a) for a in actions]))


class _BoxEnv(gym.Env):
    def __init__(self, box: gym.spaces.Box):
        self.action_space, self.observation_space = box, box


def test_bad_input_is_one_line_and_writes_nothing(runs, tmp_path, monkeypatch):
    run = runs("td3", True)
    cases = [
        ([f"run={tmp_path / 'nope'}", "format=onnx"], "no such run directory"),
        ([f"run={run}", "format=tflite"], "format='tflite' is not allowed: must be one of onnx, torchscript"),
        ([f"run={run}"], "format is required"),
        ([f"run={run}", "checkpoint=nope.pt", "format=onnx"], "no such file"),
        ([f"run={run}", "format=onnx", f"out={tmp_path}"], "is a directory"),
        (["format=onnx"], "run=<run dir> or checkpoint=<file.pt> is required"),
        # a file under another format's name (issue 43: TorchScript was written as policy.onnx)
        ([f"run={run}", "format=torchscript", f"out={tmp_path / 'policy.onnx'}"],
         f"a .onnx name says onnx, but format=torchscript writes .pt: name it {tmp_path / 'policy.pt'} or give "
         "format=onnx"),
        ([f"run={run}", "format=onnx", f"out={tmp_path / 'policy.pt'}"], "a .pt name says torchscript"),
    ]
    for args, message in cases:
        result = export_cli(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
    assert not (run / "export").exists()

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if it were not installed: import fails
    result = export_cli(f"run={run}", "format=onnx")
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert "'onnxruntime' package" in result.stderr and "pip install 'rl-cli[export]'" in result.stderr
    monkeypatch.delitem(sys.modules, "onnxruntime")

    monkeypatch.setattr("rl_cli.commands.export.TOLERANCE", -1.0)  # the check of the written file fails: nothing stays
    result = export_cli(f"run={run}", "format=torchscript", f"out={tmp_path / 'out' / 'p.pt'}")
    assert result.returncode == 1 and "differs from the policy" in result.stderr
    assert list((tmp_path / "out").iterdir()) == []


def test_out_replaces_only_what_rl_export_wrote(runs, tmp_path):
    """out= naming the run's own eval.csv, a checkpoint, or a name whose <out>.json is another file: one line,
    every file as it was. A rerun to the same out= replaces its own earlier export."""
    run = runs("td3", True)
    foreign_json = tmp_path / "policy.json"
    foreign_json.write_text("{}")
    for out, message in ((run / "eval.csv", "exists and is not a file rl-export wrote"),
                         (run / "checkpoints" / "last.pt", "exists and is not a file rl-export wrote"),
                         (tmp_path / "policy", f"its metadata would replace {foreign_json}")):
        before = {p: p.read_bytes() for p in (out, foreign_json) if p.exists()}
        result = export_cli(f"run={run}", "format=torchscript", f"out={out}")
        assert result.returncode == 2, (out, result.stderr)
        assert result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
        assert {p: p.read_bytes() for p in before} == before
    assert not (run / "eval.csv.json").exists() and not (run / "checkpoints" / "last.pt.json").exists()
    assert not (tmp_path / "policy").exists()
    again = tmp_path / "again.pt"
    for _ in range(2):  # a rerun may replace what rl-export itself wrote there
        result = export_cli(f"run={run}", "format=torchscript", f"out={again}")
        assert result.returncode == 0, result.stderr


def test_another_runs_checkpoint_gets_its_own_default_name(runs, tmp_path):
    """run=A checkpoint=<B's last.pt>: the default file under A/export/ names B, so A's own export stays A's."""
    own, other = runs("td3", True), runs("sac", False)
    first = export_cli(f"run={own}", "format=torchscript")
    assert first.returncode == 0, first.stderr
    own_file = own / "export" / "last_step300.pt"
    before = own_file.read_bytes()
    second = export_cli(f"run={own}", f"checkpoint={other / 'checkpoints' / 'last.pt'}", "format=torchscript")
    assert second.returncode == 0, second.stderr
    assert own_file.read_bytes() == before
    [named] = [p for p in (own / "export").glob("*_last_step300.pt")]
    assert named.name.startswith(f"{other.name}-") and json.loads(Path(f"{named}.json").read_text())["algo"] == "sac"
    for path in (own / "export").iterdir():  # the module's runs are shared: leave A as the other tests expect it
        path.unlink()
    (own / "export").rmdir()


def test_load_policy_takes_any_numpy_layout(runs):
    """Reversed (negative strides), strided, Fortran-ordered and read-only arrays give the same actions as a plain
    C-ordered copy, with no warning."""
    policy = rl_cli.load_policy(runs("td3", True))
    obs = observations(8)
    expected = policy(np.ascontiguousarray(obs))
    frozen = obs.copy()
    frozen.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(policy(obs[::-1]), expected[::-1])
        assert np.array_equal(policy(obs[0][::-1][::-1]), expected[0])
        assert np.array_equal(policy(np.asfortranarray(obs)), expected)
        assert np.array_equal(policy(np.repeat(obs, 2, axis=0)[::2]), expected)
        assert np.array_equal(policy(frozen), expected)


def test_load_policy_names_a_device_it_cannot_use(runs):
    from rl_cli.errors import ConfigError

    run = runs("td3", True)
    with pytest.raises(ConfigError, match=r"^device='bogus' is not allowed: must be cpu, cuda \(or cuda:N\) or auto$"):
        rl_cli.load_policy(run, device="bogus")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"^device='cuda:0' is not available on this machine"):
            rl_cli.load_policy(run, device="cuda:0")


@pytest.mark.slow
def test_rl_export_in_a_real_process(runs, tmp_path):
    run = runs("sac", False)
    result = run_cli([f"run={run}", "checkpoint=best", "format=onnx"], cwd=tmp_path, exe=RL_EXPORT,
                     env={"PYTHONPATH": str(REPO)})
    assert result.returncode == 0, result.stderr
    written = sorted(p.name for p in (run / "export").iterdir())
    assert written == ["best_step300.onnx", "best_step300.onnx.json"]


@pytest.mark.parametrize("algo", algo_options())
def test_the_policy_network_is_what_act_runs(algo):
    """rl-eval, rl-export and load_policy run ``policy_network`` after the normaliser: the agent's own ``act``."""
    import torch

    from rl_cli.training.build import build_agent

    from .conftest import compose_cfg

    agent = build_agent(compose_cfg([f"algo={algo}", "algo.obs_norm=true", "network.hidden_sizes=[16,16]"]), 5, 2,
                        torch.device("cpu"))
    agent.obs_normalizer.update(torch.randn(64, 5) * 3 + 1)
    obs = torch.randn(8, 5)
    with torch.no_grad():
        expected = agent.act(obs)
        assert torch.equal(agent.policy_network()(agent.obs_normalizer(obs)), expected)
    trained = {id(p) for net in agent.networks() for p in net.parameters()}
    policy = [id(p) for p in agent.policy_network().parameters()]
    assert policy and set(policy) <= trained  # the trained parameters themselves, not copies
