"""rl-eval on a real trained run: the saved policy reproduces training's eval, the mp4 decodes and shows the
task, and eval.record_video puts an animated GIF in TensorBoard."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

from rl_cli.analysis.run_reader import read_run

from .conftest import TINY, eval_cli, run_cli, train_cli

RL_EVAL = Path(sys.executable).parent / "rl-eval"
# HalfCheetah never terminates early; 50-step episodes keep the video short but not trivial
CHEETAH = [o for o in TINY if not o.startswith("env=")] + ["env=halfcheetah", "env.max_episode_steps=50"]


def rl_eval(*args: str):
    """rl-eval in this process; test_rl_eval_in_a_real_process runs the installed command once."""
    return eval_cli(*args)


@pytest.fixture(scope="module")
def cheetah_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("cheetah") / "run"
    result = run_cli([*CHEETAH, "eval.record_video=true", "eval.video_size=64", f"hydra.run.dir={run_dir}"],
                     cwd=run_dir.parent)
    assert result.returncode == 0, result.stderr[-2000:]
    # the console carries rl_cli's own lines and real warnings only, not PyOpenGL's INFO about its accelerator
    assert "OpenGL_accelerate" not in result.stdout + result.stderr
    return run_dir


def test_rl_eval_reproduces_the_runs_final_evaluation(cheetah_run):
    result = rl_eval(f"run={cheetah_run}", "episodes=2")  # TINY evaluates 2 episodes, from the run's eval seed
    assert result.returncode == 0, result.stderr
    report = json.loads((cheetah_run / "eval" / "last_step400_2ep_seed10000.json").read_text())
    assert report["step"] == 400 and report["env"] == "HalfCheetah-v5" and report["algo"] == "td3"
    assert report["lengths"] == [50, 50]
    assert report["return_mean"] == pytest.approx(np.mean(report["returns"]))
    assert report["return_std"] == pytest.approx(np.std(report["returns"]))
    assert report["return_mean"] == read_run(cheetah_run).final_return


def test_rl_eval_video_decodes_and_shows_the_scored_episode(cheetah_run, tmp_path):
    out = tmp_path / "scores.json"
    result = rl_eval(f"run={cheetah_run}", "checkpoint=best", "episodes=3", "seed=7", "video=true",
                     "video_size=96", f"out={out}")
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert report["seed"] == 7 and len(report["returns"]) == 3
    assert report["video_return"] == report["returns"][0]  # the video is episode 0, the one scored first
    frames = [frame for frame in imageio.get_reader(report["video"])]  # list() fails: its len() is inf
    assert len(frames) == report["video_frames"] == 51  # the reset frame and one per step
    assert frames[0].shape == (96, 96, 3)
    for frame in (frames[0], frames[-1]):
        assert frame.std() > 20, "blank frame"  # a lit scene with a checkered floor, not one colour
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1, "the cheetah never moved"


def test_training_logs_eval_videos_to_tensorboard(cheetah_run):
    images = []
    for events in (cheetah_run / "tb").glob("events.out.tfevents.*"):
        for event in EventFileLoader(str(events)).Load():
            # as TensorBoard's Images dashboard reads it: plugin "images", tensor [width, height, encoded]
            images += [(event.step, v) for v in event.summary.value if v.tag == "eval/video"]
    assert [step for step, _ in images] == [200, 400]
    for _, value in images:
        assert value.metadata.plugin_data.plugin_name == "images"
        width, height, encoded = value.tensor.string_val
        assert (width, height) == (b"64", b"64") and encoded[:6] == b"GIF89a"
        gif = imageio.mimread(encoded, format="GIF")
        assert len(gif) == 51 and np.asarray(gif[10]).std() > 20


@pytest.mark.parametrize(("args", "needle"), [
    (["run=/no/such/run"], "run=/no/such/run"),
    (["checkpoint=/no/such.pt"], "/no/such.pt"),
    (["episodes=0", "run=."], "episodes=0"),
    (["colour=red", "run=."], "colour"),
    (["episodes=many", "run=."], "episodes"),
    ([], "run=<run dir> or checkpoint=<file.pt> is required"),
    (["video_size=4", "run=."], "video_size=4"),
])
def test_rl_eval_bad_input_is_one_line(args, needle):
    result = rl_eval(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], result.stderr


def test_rl_eval_refuses_a_file_that_is_not_a_checkpoint(tmp_path):
    bogus = tmp_path / "weights.pt"
    bogus.write_bytes(b"not a checkpoint")
    result = rl_eval(f"checkpoint={bogus}")
    assert result.returncode == 2 and str(bogus) in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "eval").exists()


def test_out_replaces_only_what_rl_eval_wrote(cheetah_run, tmp_path):
    """out= naming the run's own eval.csv or a checkpoint, a .mp4 out= with video=true (the JSON and the video
    would be one file), or a JSON whose <stem>.mp4 is someone else's: one line, every file as it was. A rerun to
    the same out= replaces its own JSON and video."""
    foreign_video = tmp_path / "clip.mp4"
    foreign_video.write_bytes(b"someone's video")
    cases = [
        ([f"out={cheetah_run / 'eval.csv'}"], "exists and is not an rl-eval result"),
        ([f"out={cheetah_run / 'checkpoints' / 'last.pt'}"], "exists and is not an rl-eval result"),
        (["video=true", f"out={tmp_path / 'scores.mp4'}"], "the video would be written to the same file"),
        (["video=true", f"out={tmp_path / 'clip.json'}"], f"the video would replace {foreign_video}"),
    ]
    files = [cheetah_run / "eval.csv", cheetah_run / "checkpoints" / "last.pt", foreign_video]
    before = {path: path.read_bytes() for path in files}
    for args, message in cases:
        result = rl_eval(f"run={cheetah_run}", "episodes=1", *args)
        assert result.returncode == 2, (args, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], result.stderr
    assert {path: path.read_bytes() for path in files} == before
    assert not (tmp_path / "scores.mp4").exists() and not (tmp_path / "clip.json").exists()
    for _ in range(2):  # the second run replaces the first one's JSON and mp4
        result = rl_eval(f"run={cheetah_run}", "episodes=1", "video=true", "video_size=32",
                         f"out={tmp_path / 'again.json'}")
        assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "again.json").read_text())["video"] == str(tmp_path / "again.mp4")


def test_rl_eval_in_a_real_process(cheetah_run, tmp_path):
    result = subprocess.run([str(RL_EVAL), f"run={cheetah_run}", "episodes=1", f"out={tmp_path / 's.json'}"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == f"results: {tmp_path / 's.json'}"
    bad = subprocess.run([str(RL_EVAL), "episodes=0", f"run={cheetah_run}"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == ["error: episodes=0 is not allowed: must be >= 1"]


# make test only (8 CPU s of make test-fast): test-fast keeps TD3's scoring and video above
@pytest.mark.slow
def test_rl_eval_scores_and_films_a_sac_policy(tmp_path):
    run = tmp_path / "sac"
    trained = train_cli(*CHEETAH, "algo=sac", f"hydra.run.dir={run}")
    assert trained.returncode == 0, trained.stderr
    result = rl_eval(f"run={run}", "episodes=2", "video=true", "video_size=48")
    assert result.returncode == 0, result.stderr
    report = json.loads((run / "eval" / "last_step400_2ep_seed10000.json").read_text())
    assert report["algo"] == "sac" and report["return_mean"] == read_run(run).final_return  # tanh(mean) policy
    frames = [frame for frame in imageio.get_reader(report["video"])]
    assert len(frames) == 51 and frames[0].shape == (48, 48, 3)

