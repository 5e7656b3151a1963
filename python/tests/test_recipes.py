"""The recipes of docs/python.md, run as users run them: TorchRL's
`PettingZooWrapper` (spec check and rollouts, both envs), a BenchMARL
experiment on the `macacc` task, SuperSuit + Stable-Baselines3 PPO, and
envs shipped to worker processes (Gymnasium's AsyncVectorEnv, SB3's
SubprocVecEnv through SuperSuit, multiprocessing).

The trainers are heavy optional packages (scripts/components/requirements.txt
installs them for the test venv): a missing one fails the test under CI=true
and skips it otherwise. The traffic-grid cases also need SUMO."""

import copy
import importlib
import multiprocessing as mp
import os
import pickle
import shutil

import gymnasium
import numpy as np
import pytest

from macacc import atsc_v0, cacc_v0


def need(*modules):
    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError as e:
            msg = f"{m} is missing ({e}): pip install -r scripts/components/requirements.txt"
            if os.environ.get("CI") == "true":
                pytest.fail(msg)
            pytest.skip(msg)


def need_sumo():
    missing = [b for b in ("sumo", "netconvert") if shutil.which(b) is None]
    if missing:
        msg = f"{', '.join(missing)} missing: install SUMO (apt-get install sumo)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("atsc-cache")


# --- TorchRL ---------------------------------------------------------------


def torchrl_env(env, **kwargs):
    from torchrl.envs import PettingZooWrapper

    return PettingZooWrapper(env=env, use_mask=True, categorical_actions=True, return_state=True, **kwargs)


def test_torchrl_cacc_rollout_equals_the_env():
    need("torch", "torchrl")
    import torch
    from torchrl.envs.utils import check_env_specs

    env = torchrl_env(cacc_v0.parallel_env(scenario="catchup", vehicles=8))
    check_env_specs(env)
    torch.manual_seed(0)
    env.set_seed(3)
    td = env.rollout(600)
    # A whole episode: 600 steps of random actions without a collision
    # (catchup from seed 3) or fewer ending in one.
    done = td["next", "done"].squeeze(-1)
    assert done[-1] and not done[:-1].any()
    # The same actions through the plain env give the same rewards.
    # (TorchRL's set_seed resets once with the seed, its rollout resets
    # again unseeded: the episode's factor says which one it ran.)
    factor = float(td["vehicle", "info", "init_factor"][0, 0])
    plain = cacc_v0.parallel_env(scenario="catchup", vehicles=8)
    plain.reset(options={"init_factor": factor})
    actions = td["vehicle", "action"].numpy()
    rewards = td["next", "vehicle", "reward"].squeeze(-1).numpy()
    for t in range(len(actions)):
        _, r, *_ = plain.step(dict(zip(plain.possible_agents, actions[t].tolist())))
        np.testing.assert_allclose(rewards[t], list(r.values()), rtol=1e-6)
    assert plain.agents == [] and len(actions) == plain.t
    # The info keys reached TorchRL at every step.
    assert td["next", "vehicle", "info", "collided"].shape[:2] == (len(actions), 8)


def test_torchrl_atsc_rollout(cache):
    need("torch", "torchrl")
    need_sumo()
    from torchrl.envs.utils import check_env_specs

    from torchrl.envs.utils import MarlGroupMapType

    # Names nt1..nt25 have no "<group>_" prefix: one group for all of them.
    env = torchrl_env(
        atsc_v0.parallel_env(episode_steps=12, cache_dir=cache),
        group_map=MarlGroupMapType.ALL_IN_ONE_GROUP,
    )
    check_env_specs(env)
    td = env.rollout(100)
    assert td.batch_size[0] == 12 and td["next", "done"][-1].all()
    assert td["next", "agents", "observation"].shape == (12, 25, 12)
    assert td["next", "agents", "info", "t"][:, 0].tolist() == list(range(1, 13))
    env.close()


# --- BenchMARL ---------------------------------------------------------------


def test_benchmarl_mappo_trains_on_the_platoon(tmp_path):
    need("torch", "torchrl", "benchmarl")
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from macacc.benchmarl import MacaccTask

    task = MacaccTask.CACC.get_task({"scenario": "catchup", "vehicles": 4, "episode_steps": 100})
    cfg = ExperimentConfig.get_from_yaml()
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.max_n_frames = 400
    cfg.on_policy_collected_frames_per_batch = 200
    cfg.on_policy_n_envs_per_worker = 1
    cfg.on_policy_n_minibatch_iters = 1
    cfg.on_policy_minibatch_size = 100
    cfg.evaluation = False
    cfg.loggers = []
    cfg.create_json = False
    cfg.checkpoint_at_end = False
    cfg.save_folder = str(tmp_path)
    exp = Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=cfg,
    )
    exp.run()
    assert exp.total_frames == 400 and exp.n_iters_performed == 2
    # The package's YAML task config loads.
    assert MacaccTask.CACC.get_from_yaml().config["vehicles"] == 8


# --- SuperSuit + Stable-Baselines3 ---------------------------------------------


def sb3_venv(num_cpus, copies=2, **kwargs):
    import supersuit as ss

    # No black_death_v3: every agent of the platoon ends its episode at
    # the same step (and SuperSuit 3.11's black_death ends an episode only
    # when it is terminated and truncated at once, so it never ends ours).
    venv = ss.pettingzoo_env_to_vec_env_v1(cacc_v0.parallel_env(**kwargs))
    return ss.concat_vec_envs_v1(venv, copies, num_cpus=num_cpus, base_class="stable_baselines3")


def greedy_return(model, seed, **kwargs):
    env = cacc_v0.parallel_env(**kwargs)
    obs, _ = env.reset(seed=seed)
    total = 0.0
    while env.agents:
        actions = {a: int(model.predict(obs[a], deterministic=True)[0]) for a in env.agents}
        obs, r, *_ = env.step(actions)
        total += sum(r.values())
    return env.t, total


def test_supersuit_sb3_ppo_trains_and_runs_greedy():
    need("torch", "supersuit", "stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    settings = dict(scenario="catchup", vehicles=4, train_reward=True)
    venv = sb3_venv(0, **settings)
    assert venv.num_envs == 8  # 2 platoons x 4 agents, parameters shared
    # SuperSuit 3.11's SB3 wrapper has no seed() (PPO(seed=...) calls it):
    # seed the platoons through the wrapped env, the networks with SB3's.
    venv.venv.reset(seed=0)
    set_random_seed(0)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=2, device="cpu", verbose=0)
    model.learn(total_timesteps=4096)
    assert model.num_timesteps >= 4096
    t, total = greedy_return(model, 2000, scenario="catchup", vehicles=4)
    assert 1 <= t <= 600 and np.isfinite(total)
    venv.close()


def test_supersuit_subprocess_workers():
    """SuperSuit's num_cpus > 0 ships the env to SB3 SubprocVecEnv workers
    (it pickles the env): the steps there equal the steps here."""
    need("supersuit", "stable_baselines3")
    local = sb3_venv(0, copies=2, vehicles=3)
    remote = sb3_venv(2, copies=2, vehicles=3)
    # (ConcatVecEnv's reset seeds copy i with 5 + i; the SB3 wrapper cannot.)
    np.testing.assert_array_equal(local.venv.reset(seed=5)[0], remote.venv.reset(seed=5)[0])
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.integers(0, 4, size=local.num_envs)
        ol, rl, dl, _ = local.step(a)
        orr, rr, dr, _ = remote.step(a)
        np.testing.assert_array_equal(ol, orr)
        np.testing.assert_array_equal(rl, rr)
        np.testing.assert_array_equal(dl, dr)
    local.close()
    remote.close()


# --- Worker processes ---------------------------------------------------------


class JointPlatoon(gymnasium.Env):
    """The platoon as one Gymnasium env with a joint action (docs/python.md's
    AsyncVectorEnv recipe): observations [N, 5], rewards summed."""

    def __init__(self, **kwargs):
        self.env = cacc_v0.parallel_env(**kwargs)
        n = len(self.env.possible_agents)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(n, 5), dtype=np.float64)
        self.action_space = gymnasium.spaces.MultiDiscrete(np.full(n, 4))

    def reset(self, *, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return np.stack(list(obs.values())), infos["vehicle_1"]

    def step(self, action):
        obs, r, te, tr, infos = self.env.step(dict(zip(self.env.possible_agents, action.tolist())))
        return np.stack(list(obs.values())), sum(r.values()), any(te.values()), any(tr.values()), infos["vehicle_1"]


def test_gymnasium_async_vector_env_equals_sync():
    fns = [lambda: JointPlatoon(vehicles=3, episode_steps=30) for _ in range(2)]
    venvs = [gymnasium.vector.SyncVectorEnv(fns), gymnasium.vector.AsyncVectorEnv(fns, context="spawn")]
    outs = [v.reset(seed=4)[0] for v in venvs]
    np.testing.assert_array_equal(outs[0], outs[1])
    rng = np.random.default_rng(2)
    for _ in range(40):  # through the 30-step ends and their auto-resets
        a = rng.integers(0, 4, size=(2, 3))
        (o1, r1, te1, tr1, _), (o2, r2, te2, tr2, _) = [v.step(a) for v in venvs]
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        assert (tr1 == tr2).all() and (te1 == te2).all()
    for v in venvs:
        v.close()


def finish_episode(env):
    """Run `env` to its episode's end with fixed actions; the rewards."""
    out = []
    k = 0
    while env.agents:
        _, r, *_ = env.step({a: (k + i) % 4 for i, a in enumerate(env.agents)})
        out.append(list(r.values()))
        k += 1
    return out


def test_multiprocessing_pool_continues_a_mid_episode_env():
    env = cacc_v0.parallel_env(vehicles=3)
    env.reset(seed=9)
    for _ in range(100):
        env.step({a: 3 for a in env.agents})
    with mp.get_context("spawn").Pool(2) as pool:
        remote = pool.map(finish_episode, [env, copy.deepcopy(env)])
    here = finish_episode(env)
    assert remote[0] == remote[1] == here and len(here) == 500


def test_atsc_env_in_a_worker_process(cache):
    need_sumo()
    env = atsc_v0.parallel_env(episode_steps=6, cache_dir=cache)
    blob = pickle.dumps(env)
    with mp.get_context("spawn").Pool(1) as pool:
        remote = pool.apply(_atsc_rewards, (blob,))
    here = _atsc_rewards(blob)
    assert remote == here and len(here) == 6


def _atsc_rewards(blob):
    env = pickle.loads(blob)
    env.reset(seed=2)
    out = []
    while env.agents:
        _, r, *_ = env.step({a: 1 for a in env.agents})
        out.append(sum(r.values()))
    env.close()
    return out
