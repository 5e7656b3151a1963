"""Bad arguments raise Python exceptions carrying the Rust error's message;
the interpreter survives them."""

import numpy as np
import pytest

import macacc
from macacc import cacc_v0


def test_bad_environment_arguments():
    with pytest.raises(ValueError, match=r"config key `env.vehicles` = 0 is out of range: allowed an integer >= 1"):
        cacc_v0.parallel_env(vehicles=0)
    with pytest.raises(ValueError, match=r"unknown variant `highway`, expected `catchup` or `slowdown`"):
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
    with pytest.raises(ValueError, match=r"seed -3 is out of range: allowed integers 0..2\^64"):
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
    with pytest.raises(ValueError, match=r"the action of agent `vehicle_1` is 0.5: allowed integers 0..=3"):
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
    with pytest.raises(RuntimeError, match=r"no checkpoint to resume from"):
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
