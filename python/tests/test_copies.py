"""`macacc.cacc_v0` as the trainers' ecosystem expects it: the same info
keys at reset and at every step, pickled and deep-copied envs that continue
exactly as the original (checked bit for bit against the original itself),
and `render_mode="rgb_array"` images."""

import copy
import pickle

import numpy as np
import pytest

from macacc import cacc_v0
from macacc._render import COLLIDED, LEAD, VEHICLE


def bits(x):
    return np.asarray(x, dtype=np.float64).view(np.uint64)


def same_step(a, b):
    """Two step (or reset) tuples agree to the bit."""
    assert len(a) == len(b)
    for da, db in zip(a, b):
        assert da.keys() == db.keys()
        for k in da:
            va, vb = da[k], db[k]
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(bits(va), bits(vb))
            elif isinstance(va, float):
                assert bits(va) == bits(vb)
            else:
                assert va == vb


def random_actions(rng, agents):
    return {a: int(rng.integers(4)) for a in agents}


@pytest.mark.parametrize("inputs", ["own", "fingerprints"])
def test_info_keys_are_the_same_at_reset_and_every_step(inputs):
    env = cacc_v0.parallel_env(scenario="slowdown", vehicles=3, init_factor=1.9, inputs=inputs)
    _, infos = env.reset(seed=0)
    keys = {a: set(i) for a, i in infos.items()}
    assert keys == {a: {"init_factor", "collided"} for a in env.possible_agents}
    while env.agents:
        # No control: this platoon collides (test_api's collision case).
        _, _, _, _, infos = env.step({a: 0 for a in env.agents})
        assert {a: set(i) for a, i in infos.items()} == keys
        assert all(i["init_factor"] == 1.9 for i in infos.values())
    assert all(i["collided"] for i in infos.values())


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
@pytest.mark.parametrize("inputs", ["own", "fingerprints"])
def test_mid_episode_copy_continues_bit_for_bit(how, inputs):
    env = cacc_v0.parallel_env(scenario="catchup", vehicles=4, inputs=inputs, train_reward=True)
    rng = np.random.default_rng(5)
    env.reset(seed=11)
    for k, a in enumerate(env.possible_agents):
        env.action_space(a).seed(k)
    for _ in range(123):
        env.step(random_actions(rng, env.agents))
        if inputs == "fingerprints":
            env.set_fingerprints({a: rng.dirichlet(np.ones(4)) for a in env.agents})
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    assert twin is not env and twin._core is not env._core
    assert twin.t == env.t == 123 and twin.agents == env.agents
    np.testing.assert_array_equal(bits(twin.state()), bits(env.state()))
    # The same actions (and action-space samples: the spaces' RNGs came
    # along) step both to the same bits, through the episode's end and the
    # unseeded resets after it.
    for _ in range(3):
        while env.agents:
            sa = {a: env.action_space(a).sample() for a in env.agents}
            sb = {a: twin.action_space(a).sample() for a in twin.agents}
            assert sa == sb
            same_step(env.step(sa), twin.step(sb))
        same_step(env.reset(), twin.reset())
    assert env.init_factor == twin.init_factor


def test_copies_are_independent_and_keep_settings():
    env = cacc_v0.parallel_env(scenario="slowdown", vehicles=2, dt=0.2, init_range=(0.6, 0.7), render_mode="ansi")
    fresh = copy.deepcopy(env)  # before any reset
    assert fresh.config == env.config and fresh.agents == [] and fresh.render_mode == "ansi"
    env.reset(seed=3)
    env.step({a: 1 for a in env.agents})
    twin = pickle.loads(pickle.dumps(env))
    twin.step({a: 3 for a in twin.agents})
    assert env.t == 1 and twin.t == 2
    # The next unseeded reset is the one after seed 3 in both.
    _, i1 = env.reset()
    _, i2 = twin.reset()
    _, i3 = fresh.reset(seed=4)
    assert i1["vehicle_1"]["init_factor"] == i2["vehicle_1"]["init_factor"] == i3["vehicle_1"]["init_factor"]
    assert 0.6 <= i1["vehicle_1"]["init_factor"] < 0.7


def test_restore_refuses_a_foreign_state():
    a = cacc_v0.parallel_env(vehicles=3)
    b = cacc_v0.parallel_env(vehicles=2)
    a.reset(seed=1)
    with pytest.raises(ValueError, match=r"invalid platoon state: `h` has 3 values: expected 2"):
        b._core.restore(a._core.snapshot())
    state = a._core.snapshot()
    del state["next_seed"]
    with pytest.raises(ValueError, match=r"invalid state: no `next_seed`"):
        a._core.restore(state)


def blobs(row, colour):
    """Runs of pixels of `colour` along an image row."""
    hit = np.all(row == np.array(colour, dtype=np.uint8), axis=-1).astype(int)
    return int(np.sum(np.diff(np.concatenate([[0], hit])) == 1))


def test_rgb_array_shows_the_platoon():
    env = cacc_v0.parallel_env(vehicles=5, render_mode="rgb_array")
    env.reset(options={"init_factor": 2.0})
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (96, 640, 3)
    row = img[50]  # through the vehicles
    assert blobs(row, LEAD) == 1
    assert blobs(row, VEHICLE) == 5 and blobs(row, COLLIDED) == 0
    # Headways 40, 20, 20, 20, 20: the gap lead -> vehicle_1 is twice the
    # others, which are equal (to a pixel of rounding).
    is_car = np.all(row == VEHICLE, axis=-1)
    starts = np.flatnonzero(is_car & ~np.concatenate([[False], is_car[:-1]]))
    gaps = -np.diff(starts[::-1])
    assert gaps.max() - gaps.min() <= 1
    lead_x = np.flatnonzero(np.all(row == LEAD, axis=-1))[0]
    assert abs((lead_x - starts[-1]) - 2 * gaps.mean()) <= 1.5
    # Speeds: every vehicle at v* = 15 of v_max = 30: half-height bars (15 px).
    column = img[:, starts[0] + 2]
    assert np.sum(np.all(column == (250, 200, 40), axis=-1)) == 15
    # A collision turns the vehicles below h_min red.
    crash = cacc_v0.parallel_env(scenario="slowdown", vehicles=2, init_factor=1.9, render_mode="rgb_array")
    crash.reset()
    while crash.agents:
        crash.step({a: 0 for a in crash.agents})
    assert blobs(crash.render()[50], COLLIDED) >= 1


def test_render_without_a_mode_returns_none():
    env = cacc_v0.parallel_env(vehicles=2)
    env.reset(seed=0)
    assert env.render() is None
