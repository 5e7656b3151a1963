"""`macacc.evaluate_policy`: any Python policy evaluated as `macacc
evaluate` evaluates a run. Checked with a trained run's own greedy policy
(`load_policy`), whose report must equal `macacc.evaluate`'s to the bit."""

import numpy as np
import pytest

import macacc


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "ia2c"
    macacc.train(
        {"env": {"scenario": "catchup", "vehicles": 3}, "train": {"algorithm": "ia2c", "steps": 1200}},
        output=out,
    )
    return out


def test_a_runs_own_policy_scores_as_evaluate(run):
    policy = macacc.load_policy(run)
    want = macacc.evaluate(run, episodes=5)
    got = macacc.evaluate_policy(policy, env=policy.env_kwargs(), episodes=5)
    assert got["summary"] == want["summary"]
    assert got["episodes"] == want["episodes"]
    want = macacc.evaluate(run, seeds=[7, 8], init_range=(2.5, 3.5))
    got = macacc.evaluate_policy(policy, env=policy.env_kwargs(), seeds=[7, 8], init_range=(2.5, 3.5))
    assert got == {k: want[k] for k in got}


def test_functions_and_their_errors():
    calls = []

    def always(obs):
        calls.append(sorted(obs))
        assert all(o.shape == (5,) and o.dtype == np.float64 for o in obs.values())
        return {a: 3 for a in obs}

    out = macacc.evaluate_policy(always, env={"vehicles": 2, "episode_steps": 20}, episodes=3)
    assert out["summary"]["episodes"] == 3 and len(calls) == 60
    assert calls[0] == ["vehicle_1", "vehicle_2"]
    assert [e["seed"] for e in out["episodes"]] == [2000, 2010, 2020]
    with pytest.raises(ValueError, match=r"^the policy's action of agent `vehicle_2` is 7: allowed integers 0..=3$"):
        macacc.evaluate_policy(lambda obs: {"vehicle_1": 0, "vehicle_2": 7}, env={"vehicles": 2})
    with pytest.raises(ZeroDivisionError):
        macacc.evaluate_policy(lambda obs: 1 / 0, env={"vehicles": 2})
    with pytest.raises(ValueError, match=r"^policy is a int: allowed a function"):
        macacc.evaluate_policy(3)
    with pytest.raises(ValueError, match=r"^episodes 0 is out of range: allowed 1..=1000000$"):
        macacc.evaluate_policy(always, episodes=0)
    with pytest.raises(ValueError, match=r"^env key `inputs` is not an evaluation setting"):
        macacc.evaluate_policy(always, env={"inputs": "own"})
