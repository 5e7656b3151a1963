"""`macacc.cacc_v0.vector_env`: K platoons in one call equal K
`parallel_env`s stepped one by one (bit for bit, through terminations,
truncations, auto-resets and seeds), on one thread or several."""

import gymnasium
import numpy as np
import pytest

from macacc import cacc_v0


def bits(x):
    return np.asarray(x, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize(
    "settings",
    [
        dict(scenario="catchup", episode_steps=40),  # truncations
        dict(scenario="slowdown", init_range=(1.85, 1.95), episode_steps=150),  # collisions
    ],
)
def test_vector_equals_parallel_envs(settings):
    K, N, seed = 3, 4, 100
    venv = cacc_v0.vector_env(K, vehicles=N, **settings)
    assert venv.num_envs == K
    assert venv.observation_space.shape == (K, N, 5) and venv.action_space.shape == (K, N)
    refs = [cacc_v0.parallel_env(vehicles=N, **settings) for _ in range(K)]
    next_seed = [seed + k for k in range(K)]
    obs, infos = venv.reset(seed=seed)
    assert set(infos) == {"init_factor", "_init_factor", "collided", "_collided"}
    for k, ref in enumerate(refs):
        o, i = ref.reset(seed=next_seed[k])
        next_seed[k] += K
        np.testing.assert_array_equal(bits(obs[k]), bits(np.stack(list(o.values()))))
        assert infos["init_factor"][k] == i["vehicle_1"]["init_factor"]
    rng = np.random.default_rng(0)
    # Slowdown without control collides: mostly action 0 there.
    p = [0.97, 0.01, 0.01, 0.01] if settings["scenario"] == "slowdown" else None
    ended = [0, 0]
    for t in range(400):
        actions = rng.choice(4, size=(K, N), p=p)
        obs, rew, term, trunc, infos = venv.step(actions)
        assert obs.shape == (K, N, 5) and rew.shape == (K, N) and term.shape == trunc.shape == (K,)
        assert set(infos) == {"init_factor", "_init_factor", "collided", "_collided"}
        for k, ref in enumerate(refs):
            if not ref.agents:
                # NEXT_STEP auto-reset: this step reset platoon k.
                o, i = ref.reset(seed=next_seed[k])
                next_seed[k] += K
                assert not term[k] and not trunc[k] and not rew[k].any()
            else:
                o, r, te, tr, i = ref.step(dict(zip(ref.possible_agents, actions[k].tolist())))
                np.testing.assert_array_equal(bits(rew[k]), bits(list(r.values())))
                assert term[k] == any(te.values()) and trunc[k] == any(tr.values())
                ended[0] += bool(term[k])
                ended[1] += bool(trunc[k])
            np.testing.assert_array_equal(bits(obs[k]), bits(np.stack(list(o.values()))))
            assert infos["init_factor"][k] == i["vehicle_1"]["init_factor"]
            assert infos["collided"][k] == i["vehicle_1"]["collided"]
        assert (venv.t == [ref.t for ref in refs]).all()
    # The run went through the ends it is meant to test.
    if settings["scenario"] == "slowdown":
        assert ended[0] >= K
    else:
        assert ended[1] >= K * 5


def test_threads_give_the_same_bits():
    # Big enough for the threaded path (>= 2 x 16384 agents).
    K, N = 4096, 8
    a = cacc_v0.vector_env(K, vehicles=N, episode_steps=30, threads=1)
    b = cacc_v0.vector_env(K, vehicles=N, episode_steps=30, threads=2)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(bits(oa), bits(ob))
    rng = np.random.default_rng(1)
    for _ in range(35):
        actions = rng.integers(0, 4, size=(K, N))
        for x, y in zip(a.step(actions)[:4], b.step(actions)[:4]):
            np.testing.assert_array_equal(x, y)


def test_vector_seeds_fixed_factor_and_errors():
    venv = cacc_v0.vector_env(2, vehicles=2, init_factor=2.0)
    obs, infos = venv.reset(seed=[5, 9])
    assert (infos["init_factor"] == 2.0).all()
    _, infos = venv.reset(options={"init_factor": 1.5})
    assert (infos["init_factor"] == 1.5).all()
    ref = cacc_v0.parallel_env(vehicles=2)
    plain = cacc_v0.vector_env(2, vehicles=2)
    _, infos = plain.reset(seed=[5, 9])
    for k, s in enumerate([5, 9]):
        _, i = ref.reset(seed=s)
        assert infos["init_factor"][k] == i["vehicle_1"]["init_factor"]
    with pytest.raises(ValueError, match=r"^actions have shape \(3, 2\): allowed \(num_envs, vehicles\) = \(2, 2\)$"):
        venv.step(np.zeros((3, 2), dtype=int))
    with pytest.raises(ValueError, match=r"^actions have dtype <U1: allowed integer arrays"):
        venv.step(np.array([["1", "0"], ["0", "0"]]))
    with pytest.raises(ValueError, match=r"^actions\[1, 0\] = 4 is out of range: allowed 0..=3$"):
        venv.step(np.array([[0, 0], [4, 0]]))
    with pytest.raises(ValueError, match=r"^num_envs 0 is out of range: allowed 1..=1048576$"):
        cacc_v0.vector_env(0)
    with pytest.raises(ValueError, match=r"^threads 0 is out of range"):
        cacc_v0.vector_env(2, threads=0)
    with pytest.raises(ValueError, match=r"^seed \[1\]: allowed None, an int, or a list of num_envs = 2 ints$"):
        venv.reset(seed=[1])
    with pytest.raises(ValueError, match=r"^scenario 'x' is not allowed"):
        cacc_v0.vector_env(2, scenario="x")


def test_vector_env_is_a_gymnasium_vector_env():
    venv = cacc_v0.vector_env(4, vehicles=3)
    assert isinstance(venv, gymnasium.vector.VectorEnv)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    obs, _ = venv.reset(seed=0)
    assert venv.observation_space.contains(obs)
    venv.action_space.seed(0)
    a = venv.action_space.sample()
    assert venv.action_space.contains(a)
    venv.step(a)
    venv.close()
