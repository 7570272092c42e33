"""The Python side of robocluster-gym (run by scripts/test.sh after the wheel is installed).

ROBOCLUSTER_BIN names the `robocluster` CLI whose output the environment must reproduce bit for
bit (default: target/debug/robocluster of the repository).
"""

import json
import os
import re
import subprocess
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import robocluster
from robocluster import MarketPolicy, MissionEnv, StaticPolicy, VecMissionEnv

ROOT = Path(__file__).resolve().parents[3]
BIN = os.environ.get("ROBOCLUSTER_BIN", str(ROOT / "target" / "debug" / "robocluster"))


def cli(*args: str) -> None:
    subprocess.run([BIN, *args], check=True, stdout=subprocess.DEVNULL)


def run_episode(env, policy, **reset):
    obs, info = env.reset(**reset)
    trace = [obs]
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        trace.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            return trace, info


def test_check_env_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(MissionEnv(), skip_render_check=True)
        check_env(MissionEnv(set=3, battery_wh=300.0, seed=5), skip_render_check=True)
        check_env(gym.make("robocluster/Mission-v0", set=2).unwrapped, skip_render_check=True)


def test_gymnasiums_episode_statistics_wrapper_fits():
    """`info["episode"]` belongs to Gymnasium's RecordEpisodeStatistics (and SB3's Monitor): our
    own keys must leave it free, or the wrapper refuses the episode's end."""
    env = gym.wrappers.RecordEpisodeStatistics(MissionEnv(set=1, seed=3))
    _, info = env.reset(seed=3)
    assert "episode" not in info and info["episode_index"] == 0
    trace, info = run_episode(env, MarketPolicy(), seed=3)
    assert set(info["episode"]) >= {"r", "l"} and info["episode"]["l"] == len(trace) - 1
    assert info["episode_index"] == 0 and "metrics" in info


def test_spaces_are_the_issues():
    env = MissionEnv()
    assert env.observation_space == gym.spaces.Box(0, 1, (43,), np.float32)
    assert env.action_space == gym.spaces.MultiDiscrete([9, 9, 7, 7, 7, 7, 6])
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (43,)


@pytest.mark.parametrize("task_set,battery,missions", [(1, 325, 25), (2, 350, 8)])
def test_market_from_python_is_the_cli_bit_for_bit(tmp_path, task_set, battery, missions):
    cli("evaluate", "--method", "market", "--set", str(task_set), "--battery", str(battery),
        "--missions", str(missions), "--seed", "1", "--out", str(tmp_path / "cli.json"))
    cli("evaluate", "--method", "market", "--set", str(task_set), "--battery", str(battery),
        "--missions", str(missions), "--seed", "1", "--out", str(tmp_path / "cli.csv"))
    want = json.loads((tmp_path / "cli.json").read_text())
    env = MissionEnv(set=task_set, battery_wh=float(battery))
    market = MarketPolicy()
    rows = []
    for k in range(missions):
        _, info = run_episode(env, market, **({"seed": 1} if k == 0 else {}))
        rows.append(info["metrics"])
    assert rows == want["missions"]
    assert robocluster.summarize(rows) == want["summary"]
    robocluster.write_results(tmp_path / "py.csv", rows)
    assert (tmp_path / "py.csv").read_bytes() == (tmp_path / "cli.csv").read_bytes()


def test_static_policy_is_the_cli(tmp_path):
    levels = "8,6,6,4,6,4,3"
    cli("evaluate", "--method", "static", "--action", levels, "--missions", "6", "--seed", "4",
        "--out", str(tmp_path / "cli.json"))
    want = json.loads((tmp_path / "cli.json").read_text())["missions"]
    env, policy = MissionEnv(seed=4), StaticPolicy([int(x) for x in levels.split(",")])
    assert [run_episode(env, policy)[1]["metrics"] for _ in range(6)] == want


def test_tune_static_is_the_cli(tmp_path):
    cli("tune-static", "--set", "1", "--missions", "2", "--passes", "1", "--seed", "3",
        "--out", str(tmp_path / "cli.json"))
    want = json.loads((tmp_path / "cli.json").read_text())
    policy = robocluster.tune_static(set=1, missions=2, passes=1, seed=3)
    assert policy.search == want
    assert policy.levels.tolist() == want["best"]["levels"]


def random_policy(seed):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.integers(0, robocluster.SUB_ACTIONS)


def same_trace(a, b):
    assert len(a) == len(b)
    assert np.array_equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:]):
        assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


def test_same_seed_same_episode_and_the_stream_goes_on():
    env = MissionEnv(set=2)
    t1, i1 = run_episode(env, random_policy(0), seed=42)
    t2, i2 = run_episode(env, random_policy(0), seed=42)
    same_trace(t1, t2)
    assert i1 == i2
    # The next plain reset is episode 1 of the stream: mission derive_seed(42, 1).
    t3, i3 = run_episode(env, random_policy(1))
    t4, i4 = run_episode(MissionEnv(set=2), random_policy(1), options={"mission_seed": robocluster.derive_seed(42, 1)})
    same_trace(t3, t4)
    assert i3["mission_seed"] == i4["mission_seed"] == robocluster.derive_seed(42, 1)
    assert (i3["episode_index"], i4["episode_index"]) == (1, 0)
    other, _ = run_episode(env, random_policy(0), seed=43)
    assert not np.array_equal(other[1][0], t1[1][0])
    # The constructor's seed is the stream's when the first reset has none.
    t5, _ = run_episode(MissionEnv(set=2, seed=42), random_policy(0))
    same_trace(t1, t5)


def test_the_vector_env_is_n_single_envs():
    config = {"max_iterations": 40}
    n, seed = 3, 17
    vec = VecMissionEnv(n, set=1, config=config)
    singles = [MissionEnv(set=1, config=config) for _ in range(n)]
    obs, infos = vec.reset(seed=seed)
    for i, e in enumerate(singles):
        o, info = e.reset(seed=seed + i)
        assert np.array_equal(obs[i], o)
        assert infos["mission_seed"][i] == info["mission_seed"]
    rng = np.random.default_rng(5)
    ended = 0
    for _ in range(80):
        actions = rng.integers(0, robocluster.SUB_ACTIONS, size=(n, 7))
        obs, rewards, term, trunc, infos = vec.step(actions)
        assert obs.shape == (n, 43) and rewards.shape == term.shape == trunc.shape == (n,)
        for i, e in enumerate(singles):
            o, r, t, u, info = e.step(actions[i])
            assert (rewards[i], term[i], trunc[i]) == (r, t, u)
            if t or u:
                ended += 1
                assert infos["_final_obs"][i] and np.array_equal(infos["final_obs"][i], o)
                assert infos["final_info"]["metrics"][i] == info["metrics"]
                o, info = e.reset()
            else:
                assert "_final_obs" not in infos or not infos["_final_obs"][i]
            assert np.array_equal(obs[i], o)
            assert infos["episode_index"][i] == info["episode_index"]
    assert ended > n
    made = gym.make_vec("robocluster/Mission-v0", num_envs=2, vectorization_mode="vector_entry_point")
    assert made.reset(seed=[3, 4])[0].shape == (2, 43)


def test_policies():
    obs, _ = MissionEnv().reset(seed=0)
    assert MarketPolicy()(obs).tolist() == robocluster.MARKET_ACTION == [0, 0, 6, 6, 6, 6, 5]
    assert MarketPolicy()(np.stack([obs, obs])).shape == (2, 7)
    assert MarketPolicy().predict(obs)[0].tolist() == robocluster.MARKET_ACTION
    with pytest.raises(ValueError, match="shape"):
        MarketPolicy()(obs[:5])
    with pytest.raises(ValueError, match=r"action\[6\] = 6 is out of range"):
        StaticPolicy([0, 0, 0, 0, 0, 0, 6])


def test_bad_inputs_raise_and_change_nothing():
    env = MissionEnv()
    with pytest.raises(RuntimeError, match="before reset"):
        env._core.step(np.zeros(7, dtype=np.int64))
    env.reset(seed=9)
    reference = MissionEnv()
    reference.reset(seed=9)
    bad = [
        (ValueError, r"action\[0\] = 9 is out of range", [9, 0, 0, 0, 0, 0, 0]),
        (ValueError, r"action\[2\] = -1 is out of range", [0, 0, -1, 0, 0, 0, 0]),
        (ValueError, "7 levels", [0, 0, 0]),
        (ValueError, "1 dimension", np.zeros((2, 7), dtype=np.int64)),
        (TypeError, "must hold integers, got dtype", np.zeros(7)),
        (TypeError, "must hold integers", ["a"] * 7),
    ]
    for exc, msg, action in bad:
        with pytest.raises(exc, match=msg):
            env.step(action)
    # Nothing moved: the next good step is the reference's.
    a = np.array(robocluster.MARKET_ACTION, dtype=np.int32)
    assert np.array_equal(env.step(a)[0], reference.step(a)[0])
    run_episode(env, MarketPolicy(), seed=9)
    with pytest.raises(RuntimeError, match="has ended"):
        env.step(a)
    for kwargs, exc, msg in [
        ({"set": 4}, ValueError, "set must be 1, 2 or 3"),
        ({"battery_wh": -1.0}, ValueError, "battery_wh"),
        ({"battery_wh": float("nan")}, ValueError, "battery_wh"),
        ({"config": {"batery_wh": 3.0}}, ValueError, "unknown setting `batery_wh`"),
        ({"config": "/nonexistent/settings.toml"}, ValueError, "/nonexistent/settings.toml"),
        ({"config": 5}, TypeError, "config must be None, a path"),
        ({"reward": {"progres": 1.0}}, ValueError, "progres"),
        ({"reward": {"time": float("inf")}}, ValueError, "time"),
        ({"seed": -1}, ValueError, "seed must be an int"),
        ({"render_mode": "human"}, ValueError, "render_mode"),
    ]:
        with pytest.raises(exc, match=msg):
            MissionEnv(**kwargs)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"mision_seed": 3})
    with pytest.raises(TypeError, match="seed must be an int"):
        env.reset(seed=1.5)
    vec = VecMissionEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 7), dtype=np.int64))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 7\)"):
        vec.step(np.zeros((3, 7), dtype=np.int64))
    with pytest.raises(ValueError, match=r"environment 1: action\[4\] = 7"):
        vec.step(np.array([robocluster.MARKET_ACTION, [0, 0, 0, 0, 7, 0, 0]]))
    with pytest.raises(ValueError, match="3 seeds for 2 environments"):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="num_envs must be 1"):
        VecMissionEnv(0)
    with pytest.raises(ValueError, match=r"\.json or \.csv"):
        robocluster.write_results("/tmp/rows.txt", [])


def test_the_readme_example_runs():
    text = (ROOT / "README.md").read_text()
    using = text[text.index("## Using it"):]
    code = re.search(r"```python\n(.*?)```", using, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
