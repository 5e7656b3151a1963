"""PettingZoo's own conformance tests, and the API details they leave out."""

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from macacc import cacc_v0


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(scenario="slowdown", vehicles=3, inputs="ia2c"),
        dict(vehicles=1, inputs="fprint"),
        dict(vehicles=4, inputs="consensus", train_reward=True, init_range=(2.5, 3.5)),
    ],
)
def test_parallel_api(kwargs):
    parallel_api_test(cacc_v0.parallel_env(**kwargs), num_cycles=1000)


def test_aec_conversion():
    api_test(cacc_v0.env(vehicles=3), num_cycles=300)


@pytest.mark.parametrize("scenario", ["catchup", "slowdown"])
def test_parallel_seed(scenario):
    parallel_seed_test(lambda: cacc_v0.parallel_env(scenario=scenario, vehicles=5), num_cycles=700)


def test_spaces_are_the_same_objects_and_fit_the_inputs():
    env = cacc_v0.parallel_env(vehicles=4, inputs="fprint")
    # Chain ends have one neighbour: 5 + 5 + 4; the middle two: 5 + 10 + 8.
    dims = [env.observation_space(a).shape[0] for a in env.possible_agents]
    assert dims == [14, 23, 23, 14]
    obs, _ = env.reset(seed=3)
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        assert env.action_space(a).n == 4
        assert obs[a].dtype == np.float64 and obs[a].shape == (env.observation_space(a).shape[0],)
    # Fingerprints: uniform after reset, at the end of the input in
    # neighbour order.
    np.testing.assert_array_equal(obs["vehicle_2"][15:], np.full(8, 0.25))
    env.set_fingerprints({"vehicle_1": np.array([1.0, 0.0, 0.0, 0.0]), "vehicle_3": np.array([0.0, 0.0, 0.5, 0.5])})
    obs, *_ = env.step({a: 0 for a in env.agents})
    np.testing.assert_array_equal(obs["vehicle_2"][15:], [1, 0, 0, 0, 0, 0, 0.5, 0.5])
    # Neighbour blocks are the neighbours' own observations.
    own, _ = cacc_v0.parallel_env(vehicles=4).reset(seed=3)
    nb, _ = cacc_v0.parallel_env(vehicles=4, inputs="neighbours").reset(seed=3)
    np.testing.assert_array_equal(nb["vehicle_2"], np.concatenate([own["vehicle_2"], own["vehicle_1"], own["vehicle_3"]]))


def test_seeded_reset_matches_the_drawn_factor_and_options():
    env = cacc_v0.parallel_env(vehicles=2)
    _, infos = env.reset(seed=7)
    f7 = infos["vehicle_1"]["init_factor"]
    assert 1.5 <= f7 < 2.5
    # Catchup: the leader's headway is h* a = 20 a.
    assert env.state()[0] == 20.0 * f7
    _, infos = env.reset(seed=8)
    assert infos["vehicle_1"]["init_factor"] != f7
    _, infos = env.reset(seed=7)
    assert infos["vehicle_1"]["init_factor"] == f7
    # Without a seed: the seed after the previous one (8).
    _, infos = env.reset()
    f8 = cacc_v0.parallel_env(vehicles=2).reset(seed=8)[1]["vehicle_1"]["init_factor"]
    assert infos["vehicle_1"]["init_factor"] == f8
    env.reset(options={"init_factor": 2.0})
    assert env.state()[0] == 40.0
    fixed = cacc_v0.parallel_env(vehicles=2, init_factor=3.0)
    fixed.reset(seed=1)
    assert fixed.state()[0] == 60.0


def test_time_limit_is_a_truncation():
    env = cacc_v0.parallel_env(vehicles=2, episode_steps=5)
    env.reset(seed=0)
    for t in range(5):
        assert env.agents == ["vehicle_1", "vehicle_2"]
        _, _, term, trunc, info = env.step({"vehicle_1": 1, "vehicle_2": 1})
        assert not any(term.values())
        assert all(trunc.values()) == (t == 4)
        # The keys of reset's infos, at every step.
        assert info["vehicle_1"] == {"init_factor": env.init_factor, "collided": False}
    assert env.agents == []


def test_collision_is_a_termination():
    # Slowdown b = 1.9 with no control (action 0: u = 0): the leader keeps
    # 28.5 m/s behind a lead vehicle slowing to 15 m/s, and closes its 20 m
    # headway within 10 s (the gap shrinks by about 0.225 t^2 m).
    env = cacc_v0.parallel_env(scenario="slowdown", vehicles=2, init_factor=1.9)
    env.reset()
    for t in range(1, 200):
        _, rew, term, trunc, info = env.step({a: 0 for a in env.agents})
        if any(term.values()):
            break
    assert 80 <= t <= 100
    assert all(term.values()) and not any(trunc.values())
    assert info["vehicle_1"]["collided"] and info["vehicle_2"]["collided"]
    assert rew == {"vehicle_1": -1000.0, "vehicle_2": -1000.0}
    assert env.state()[0] < 1.0
    assert env.agents == []


def test_render_and_state():
    env = cacc_v0.parallel_env(vehicles=3, render_mode="ansi")
    env.reset(options={"init_factor": 2.0})
    text = env.render()
    assert "t=0/600" in text and "vehicle_3" in text and "40.000" in text
    s = env.state()
    np.testing.assert_array_equal(s, [40, 20, 20, 15, 15, 15, 0, 0, 0])
    assert env.state_space.contains(s)
    env.close()
