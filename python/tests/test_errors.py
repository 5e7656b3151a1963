"""Bad arguments raise Python exceptions carrying the Rust error's message;
the interpreter survives them."""

import numpy as np
import pytest

import macacc
from macacc import cacc_v0


def test_bad_environment_arguments():
    with pytest.raises(ValueError, match=r"^config key `env.vehicles` = 0 is out of range: allowed an integer in 1..=4096$"):
        cacc_v0.parallel_env(vehicles=0)
    with pytest.raises(ValueError, match=r"^scenario 'highway' is not allowed: allowed 'catchup', 'slowdown'$"):
        cacc_v0.parallel_env(scenario="highway")
    with pytest.raises(ValueError, match=r"unknown field `vehicle`"):
        cacc_v0.parallel_env(vehicle=3)
    with pytest.raises(ValueError, match=r"`env.init_range` = \[2, 1\] is out of range"):
        cacc_v0.parallel_env(init_range=(2.0, 1.0))
    with pytest.raises(ValueError, match=r"config key `env.dt` = -0.1 is out of range: allowed a finite number > 0"):
        cacc_v0.parallel_env(dt=-0.1)
    with pytest.raises(ValueError, match=r"unknown inputs `pixels`: allowed own, neighbours"):
        cacc_v0.parallel_env(inputs="pixels")
    with pytest.raises(ValueError, match=r"init_factor -1 is out of range: allowed a finite number > 0"):
        cacc_v0.parallel_env(init_factor=-1.0)
    env = cacc_v0.parallel_env(vehicles=2)
    with pytest.raises(ValueError, match=r"init_factor 0 is out of range"):
        env.reset(options={"init_factor": 0.0})
    with pytest.raises(ValueError, match=r"^seed -3 is out of range: allowed None or integers 0..2\^64$"):
        env.reset(seed=-3)


def test_bad_actions():
    env = cacc_v0.parallel_env(vehicles=3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^expected 3 actions \(one per agent\), got 2$"):
        env.step({"vehicle_1": 0, "vehicle_2": 0})
    with pytest.raises(ValueError, match=r"^action 4 of agent 1 is out of range: allowed 0..=3 \(agent 1 is `vehicle_2`\)$"):
        env.step({"vehicle_1": 0, "vehicle_2": 4, "vehicle_3": 0})
    with pytest.raises(ValueError, match=r"^action -1 of agent 2 \(`vehicle_3`\) is out of range: allowed 0..=3$"):
        env.step({"vehicle_1": 0, "vehicle_2": 0, "vehicle_3": -1})
    with pytest.raises(ValueError, match=r"no action for agent `vehicle_3`"):
        env.step({"vehicle_1": 0, "vehicle_2": 0, "car": 0})
    with pytest.raises(ValueError, match=r"^the action of agent `vehicle_1` is 0.5 \(float\): allowed integers 0..=3$"):
        env.step({"vehicle_1": 0.5, "vehicle_2": 0, "vehicle_3": 0})
    # A rejected step changed nothing; numpy integers are actions.
    assert env.t == 0
    env.step({a: np.int64(2) for a in env.agents})
    assert env.t == 1
    with pytest.raises(ValueError, match=r"unknown agent `vehicle_9`"):
        env.set_fingerprints({"vehicle_9": np.zeros(4)})
    with pytest.raises(ValueError, match=r"has 3 values: expected 4"):
        env.set_fingerprints({"vehicle_1": np.zeros(3)})


def test_step_after_the_end():
    env = cacc_v0.parallel_env(vehicles=1, episode_steps=1)
    with pytest.raises(RuntimeError, match=r"the episode has ended; reset the environment before stepping"):
        env.step({"vehicle_1": 0})
    env.reset(seed=0)
    env.step({"vehicle_1": 0})
    with pytest.raises(RuntimeError, match=r"the episode has ended"):
        env.step({"vehicle_1": 0})


def test_bad_runs_and_configs(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(ValueError, match=rf"run directory {missing} does not exist"):
        macacc.load_policy(missing)
    with pytest.raises(ValueError, match=rf"run directory {missing} does not exist"):
        macacc.evaluate(missing)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"is not a macacc run directory: cannot read config file"):
        macacc.load_policy(tmp_path / "empty")
    with pytest.raises(ValueError, match=r"config key `train.gamma` = 1.5 is out of range: allowed a number in \[0, 1\]"):
        macacc.train({"train": {"gamma": 1.5}}, output=tmp_path / "x")
    with pytest.raises(ValueError, match=r"unknown field `bogus`"):
        macacc.train({"bogus": {}}, output=tmp_path / "x")
    with pytest.raises(ValueError, match=r"cannot read config file"):
        macacc.train(tmp_path / "missing.toml", output=tmp_path / "x")
    with pytest.raises(RuntimeError, match=r"has no checkpoint yet.*cannot be resumed"):
        macacc.train(output=tmp_path / "empty", resume=True)
    macacc.train({"env": {"vehicles": 1}, "train": {"steps": 60}}, output=tmp_path / "run")
    # The same finished run again: done already, nothing retrained.
    model = (tmp_path / "run" / "model.safetensors").read_bytes()
    macacc.train({"env": {"vehicles": 1}, "train": {"steps": 60}}, output=tmp_path / "run")
    assert (tmp_path / "run" / "model.safetensors").read_bytes() == model
    with pytest.raises(ValueError, match=r"holds a finished run of another configuration \(it differs in train.steps\); choose another output, or train this run further with resume=True"):
        macacc.train({"env": {"vehicles": 1}, "train": {"steps": 120}}, output=tmp_path / "run")
    with pytest.raises(ValueError, match=r"^resume=True continues a run with its own configuration: only steps may be given with it, not config$"):
        macacc.train({"env": {"vehicles": 1}}, output=tmp_path / "run", resume=True)
    with pytest.raises(ValueError, match=r"expected the observations of 1 agents"):
        macacc.load_policy(tmp_path / "run").act({})
    with pytest.raises(ValueError, match=r"the observation of `vehicle_1` must be a 1-d float64 array of at least 5 values"):
        macacc.load_policy(tmp_path / "run").act({"vehicle_1": np.zeros(3)})
    with pytest.raises(ValueError, match=r"^episodes 0 is out of range: allowed 1..=1000000$"):
        macacc.evaluate(tmp_path / "run", episodes=0)


# Issue 26, item 7: every error names the argument and its allowed values.


def test_arguments_of_the_wrong_kind_are_named():
    with pytest.raises(ValueError, match=r"^scenario None is not allowed: allowed 'catchup', 'slowdown'$"):
        cacc_v0.parallel_env(scenario=None)
    with pytest.raises(ValueError, match=r"^config key `env.vehicles` = 100000000000000000000 is out of range: allowed an integer in 1..=4096$"):
        cacc_v0.parallel_env(vehicles=10**20)
    with pytest.raises(ValueError, match=r"^config key `env.vehicles` = 2.0 is out of range"):
        cacc_v0.parallel_env(vehicles=2.0)
    with pytest.raises(ValueError, match=r"^config key `env.vehicles` = True is out of range"):
        cacc_v0.parallel_env(vehicles=True)
    with pytest.raises(ValueError, match=r"^config key `env.dt` = 'fast' \(str\): allowed a number$"):
        cacc_v0.parallel_env(dt="fast")
    with pytest.raises(ValueError, match=r"^config key `env.episode_steps` = -5 \(int\): allowed an integer >= 0$"):
        cacc_v0.parallel_env(episode_steps=-5)
    with pytest.raises(ValueError, match=r"^config key `env.episode_steps` = 10000000000000000000000 is out of range: allowed integers in -2\^63..2\^64$"):
        cacc_v0.parallel_env(episode_steps=10**22)
    with pytest.raises(ValueError, match=r"^config key `env.dt` = \[0.1\] \(list\): allowed a number$"):
        cacc_v0.parallel_env(dt=[0.1])
    with pytest.raises(ValueError, match=r"^init_factor 'big' \(str\): allowed None or a finite number > 0$"):
        cacc_v0.parallel_env(init_factor="big")
    with pytest.raises(ValueError, match=r"^inputs 3: allowed a string"):
        cacc_v0.parallel_env(inputs=3)
    with pytest.raises(ValueError, match=r"^render_mode 'human' is not allowed: allowed 'None', 'ansi', 'rgb_array'$"):
        cacc_v0.parallel_env(render_mode="human")
    with pytest.raises(ValueError, match=r"^init_range 2.0: allowed None or two numbers"):
        cacc_v0.parallel_env(init_range=2.0)
    env = cacc_v0.parallel_env(vehicles=2)
    with pytest.raises(ValueError, match=r"^seed '3' is out of range: allowed None or integers 0..2\^64$"):
        env.reset(seed="3")
    with pytest.raises(ValueError, match=r"^options\['init_factor'\] 'x' \(str\): allowed None"):
        env.reset(options={"init_factor": "x"})
    # numpy scalars are numbers, as Python's are.
    e = cacc_v0.parallel_env(vehicles=np.int64(3), dt=np.float32(0.1), episode_steps=np.uint16(50))
    assert e.config["vehicles"] == 3 and e.config["episode_steps"] == 50
    e.reset(seed=np.int64(4))


def test_string_and_other_actions_are_named():
    env = cacc_v0.parallel_env(vehicles=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^the action of agent `vehicle_2` is '1' \(str\): allowed integers 0..=3$"):
        env.step({"vehicle_1": 0, "vehicle_2": "1"})
    with pytest.raises(ValueError, match=r"^the action of agent `vehicle_1` is True \(bool\): allowed integers 0..=3$"):
        env.step({"vehicle_1": True, "vehicle_2": 0})
    with pytest.raises(ValueError, match=r"^the action of agent `vehicle_1` is None \(NoneType\): allowed integers 0..=3$"):
        env.step({"vehicle_1": None, "vehicle_2": 0})
    with pytest.raises(ValueError, match=r"^actions is a list: allowed a dict"):
        env.step([0, 0])
    assert env.t == 0


def test_config_dicts_with_numpy_values(tmp_path):
    cfg = {"env": {"vehicles": np.int64(1)}, "train": {"steps": np.int64(60), "gamma": np.float64(0.99)}}
    out = macacc.train(cfg, output=tmp_path / "run")
    assert out["env"]["vehicles"] == 1 and out["train"]["steps"] == 60
    with pytest.raises(ValueError, match=r"^config key `train.gamma` = 'high' is a str|config key `train.gamma`"):
        macacc.train({"train": {"gamma": object()}}, output=tmp_path / "x")
    with pytest.raises(ValueError, match=r"^config is a int: allowed None, a dict"):
        macacc.train(3, output=tmp_path / "x")
    with pytest.raises(ValueError, match=r"^steps -1 is out of range: allowed 1..="):
        macacc.train(output=tmp_path / "run", resume=True, steps=-1)
    with pytest.raises(ValueError, match=r"^episodes -1 is out of range: allowed 1..=1000000$"):
        macacc.evaluate(tmp_path / "run", episodes=-1)
    with pytest.raises(ValueError, match=r"^episodes 2.5 is out of range: allowed 1..=1000000$"):
        macacc.evaluate(tmp_path / "run", episodes=2.5)
    with pytest.raises(ValueError, match=r"^seeds\[\] -4 is out of range: allowed 0..="):
        macacc.evaluate(tmp_path / "run", seeds=[1, -4])
    with pytest.raises(ValueError, match=r"^seeds 7: allowed None or a list"):
        macacc.evaluate(tmp_path / "run", seeds=7)
    with pytest.raises(ValueError, match=r"^init_range 'wide': allowed None or two numbers"):
        macacc.evaluate(tmp_path / "run", init_range="wide")
    with pytest.raises(ValueError, match=r"^greedy 'yes': allowed None, True or False$"):
        macacc.evaluate(tmp_path / "run", greedy="yes")
    ev = macacc.evaluate(tmp_path / "run", episodes=np.int64(2))
    assert len(ev["episodes"]) == 2


def test_policies_refuse_non_finite_observations(tmp_path):
    macacc.train({"env": {"vehicles": 2}, "train": {"steps": 60}}, output=tmp_path / "run")
    policy = macacc.load_policy(tmp_path / "run")
    policy.reset()
    good = {"vehicle_1": np.zeros(5), "vehicle_2": np.zeros(5)}
    assert set(policy.act(good)) == {"vehicle_1", "vehicle_2"}
    for bad, shown in ((np.nan, "NaN"), (np.inf, "inf"), (-np.inf, "-inf")):
        obs = dict(good, vehicle_2=np.array([0.0, 0.0, bad, 0.0, 0.0]))
        with pytest.raises(ValueError, match=rf"^the observation of `vehicle_2` holds {shown} at index 2: allowed finite numbers$"):
            policy.act(obs)
    with pytest.raises(ValueError, match=r"^the observation of `vehicle_1` holds NaN at index 0"):
        policy.act({"vehicle_1": np.full(5, np.nan), "vehicle_2": np.full(5, np.nan)})
    with pytest.raises(ValueError, match=r"^obs is a list: allowed a dict"):
        policy.act([np.zeros(5), np.zeros(5)])
