"""`macacc.atsc_v0`: the SUMO traffic grid as a PettingZoo env.

These tests run the real `sumo` (docs/model.md section 9); they fail under CI=true
when it is missing and skip otherwise. Episodes are short (12-30 steps of
5 s) so the module costs a few seconds of SUMO."""

import gc
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import macacc
from macacc import atsc_v0

from conftest import read_csv, run_cli

SHORT = 12  # steps per episode in most tests (60 s of traffic)


@pytest.fixture(scope="module", autouse=True)
def sumo_present():
    missing = [b for b in ("sumo", "netconvert") if shutil.which(b) is None]
    if missing:
        msg = f"{', '.join(missing)} missing: install SUMO (apt-get install sumo)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """One network cache for the module (netconvert runs once)."""
    return tmp_path_factory.mktemp("atsc-cache")


def alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


def test_parallel_api(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache)
    parallel_api_test(env, num_cycles=SHORT + 5)
    env.close()


def test_parallel_seed(cache):
    parallel_seed_test(lambda: atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache))


def test_agents_spaces_and_graph(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache, inputs="neighbours")
    assert env.possible_agents == [f"nt{k}" for k in range(1, 26)]
    # Grid neighbours, row by row: a corner has 2, an edge 3, the inside 4.
    assert env.neighbours["nt1"] == ["nt2", "nt6"]
    assert env.neighbours["nt3"] == ["nt2", "nt4", "nt8"]
    assert env.neighbours["nt13"] == ["nt8", "nt12", "nt14", "nt18"]
    # Own 12 waves, then 12 per neighbour.
    assert env.observation_space("nt1").shape == (36,)
    assert env.observation_space("nt13").shape == (60,)
    assert env.action_space("nt7").n == 5
    assert env.observation_space("nt1") is env.observation_space("nt1")
    obs, infos = env.reset(seed=5)
    # docs/model.md section 9: the first observation is read before any simulation step.
    assert all(not o.any() for o in obs.values())
    assert infos["nt1"]["seed"] == 5
    env.close()


def test_trajectory_equals_simulate_csv(tmp_path, macacc_bin):
    """30 steps of random phases through the Python env equal `macacc
    simulate --env atsc`'s CSV for the same seed, to the bit."""
    steps, seed = 30, 17
    rng = np.random.default_rng(20261215)
    actions = rng.integers(0, 5, size=(steps, 25))
    # Hold phases for a few steps too (no yellow when the phase stays).
    actions[10:14] = actions[9]
    path = tmp_path / "actions.txt"
    path.write_text("".join(",".join(str(a) for a in row) + "\n" for row in actions))
    out = tmp_path / "traj.csv"
    run_cli(macacc_bin, "simulate", "--env", "atsc", "--seed", str(seed), "--actions", str(path), "--output", str(out))
    rows = read_csv(out)
    assert len(rows) == steps + 1

    env = atsc_v0.parallel_env()
    agents = env.possible_agents

    def check(row, obs, rewards, t):
        assert int(row["step"]) == t
        for i, a in enumerate(agents, start=1):
            want = [float(row[f"o_{i}_{k}"]) for k in range(1, 13)]
            assert obs[a].tolist() == want, f"obs of {a} at step {t}"
            want_r = 0.0 if rewards is None else rewards[a]
            assert float(row[f"r_{i}"]) == want_r, f"reward of {a} at step {t}"

    obs, _ = env.reset(seed=seed)
    check(rows[0], obs, None, 0)
    nonzero = 0
    for t in range(steps):
        obs, rewards, terms, truncs, _ = env.step({a: int(actions[t, i]) for i, a in enumerate(agents)})
        check(rows[t + 1], obs, rewards, t + 1)
        assert not any(terms.values()) and not any(truncs.values())
        nonzero += sum(r != 0 for r in rewards.values())
    # Traffic arrived at some intersections (the comparison is not of zeros).
    assert nonzero > 0
    env.close()


def test_episode_end_truncates_and_closes_sumo(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache, record_metrics=True)
    env.reset(seed=3)
    pid = env.sumo_pid
    assert pid is not None and alive(pid)
    for t in range(1, SHORT + 1):
        _, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
        assert all(r <= 0 for r in rewards.values())
        assert not any(terms.values())
        assert all(truncs.values()) == (t == SHORT)
    assert env.agents == [] and env.sumo_pid is None and not alive(pid)
    # The metrics are the env's, not an info key (infos keep reset's keys).
    assert infos["nt1"] == {"seed": 3, "t": SHORT}
    m = env.episode_metrics
    # Every simulated second is sampled; queues and waits are >= 0.
    assert m["seconds"] == SHORT * 5
    assert m["avg_queue"] >= 0 and m["avg_wait_s"] >= 0 and m["arrived"] >= 0
    with pytest.raises(RuntimeError, match="the episode has ended"):
        env.step({a: 0 for a in env.possible_agents})
    # The env starts again after its episode ended.
    env.reset(seed=4)
    assert alive(env.sumo_pid)
    env.close()


def test_close_and_collection_stop_sumo(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache)
    env.reset(seed=1)
    pid = env.sumo_pid
    env.step({a: 0 for a in env.agents})
    env.close()
    assert not alive(pid) and env.agents == []
    # A reset mid-episode replaces the SUMO; dropping the env kills it.
    env.reset(seed=1)
    first = env.sumo_pid
    env.reset(seed=2)
    second = env.sumo_pid
    assert first != second and not alive(first) and alive(second)
    del env
    gc.collect()
    assert not alive(second)


def test_bad_arguments_raise(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache)
    with pytest.raises(ValueError, match=r"seed -1 is out of range: SUMO takes seeds in 0..=2147483647"):
        env.reset(seed=-1)
    with pytest.raises(ValueError, match=r"seed 2147483648 is out of range"):
        env.reset(seed=2**31)
    env.reset(seed=1)
    acts = {a: 0 for a in env.agents}
    with pytest.raises(ValueError, match=r"action 5 of agent 6 .*allowed 0..=4.*`nt7`"):
        env.step({**acts, "nt7": 5})
    with pytest.raises(ValueError, match=r"no action for agent `nt1`"):
        env.step({**{k: v for k, v in acts.items() if k != "nt1"}, "x": 0})
    with pytest.raises(ValueError, match=r"expected 25 actions \(one per agent\), got 24"):
        env.step({k: v for k, v in acts.items() if k != "nt1"})
    # A bad action leaves the episode running.
    env.step(acts)
    assert env.t == 1
    env.close()
    with pytest.raises(ValueError, match=r"atsc.episode_steps"):
        atsc_v0.parallel_env(episode_steps=0)
    with pytest.raises(ValueError, match=r"unknown field `episode_step`"):
        atsc_v0.parallel_env(episode_step=3)
    with pytest.raises(ValueError, match=r"unknown inputs `x`"):
        atsc_v0.parallel_env(inputs="x", cache_dir=cache)


def test_missing_sumo_says_how_to_install(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache, sumo="/nonexistent/sumo")
    with pytest.raises(RuntimeError, match=r"apt-get install"):
        env.reset(seed=1)
    with pytest.raises(RuntimeError, match=r"apt-get install"):
        atsc_v0.parallel_env(cache_dir=cache, netconvert="/nonexistent/netconvert", peak_flow1=1000.0)


def test_fingerprint_inputs(cache):
    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache, inputs="fingerprints")
    # nt1: own 12, nt2's and nt6's 12, then their 5 probabilities each.
    assert env.observation_space("nt1").shape == (12 + 24 + 10,)
    obs, _ = env.reset(seed=2)
    assert obs["nt1"][36:].tolist() == [0.2] * 10
    p = np.array([0.1, 0.2, 0.3, 0.4, 0.0])
    env.set_fingerprints({"nt2": p})
    obs, *_ = env.step({a: 0 for a in env.agents})
    assert obs["nt1"][36:41].tolist() == p.tolist() and obs["nt1"][41:].tolist() == [0.2] * 5
    with pytest.raises(ValueError, match=r"unknown agent `nt26`: allowed nt1..nt25"):
        env.set_fingerprints({"nt26": p})
    env.close()


def test_load_policy_and_evaluate_equal_the_cli(tmp_path, macacc_bin):
    """A trained grid policy from Python takes the actions `macacc evaluate
    --greedy` takes: the same per-episode reward, to the bit; and
    macacc.evaluate writes the CLI's eval.json."""
    cfg = tmp_path / "atsc.toml"
    cfg.write_text(
        'environment = "atsc"\n[atsc]\nepisode_steps = 24\nn_step = 12\n'
        '[train]\nalgorithm = "neurcomm"\nsteps = 48\nseed = 5\n'
    )
    run = tmp_path / "runs" / "neurcomm"
    run_cli(macacc_bin, "train", "--config", str(cfg), "--output", str(run))
    cli = tmp_path / "cli-eval.json"
    run_cli(macacc_bin, "evaluate", "--run", str(run), "--greedy", "--episodes", "2", "--output", str(cli))
    want = json.loads(cli.read_text())

    policy = macacc.load_policy(run)
    assert policy.environment == "atsc"
    env = policy.make_env()
    assert env.possible_agents[0] == "nt1" and env.config["episode_steps"] == 24
    for ep in want["episodes"]:
        obs, _ = env.reset(seed=ep["seed"])
        policy.reset()
        total, steps = 0.0, 0
        while env.agents:
            obs, rewards, *_ = env.step(policy.act(obs))
            total += sum(rewards[a] for a in env.possible_agents)
            steps += 1
        assert steps == ep["steps"] == 24
        assert total / steps == ep["reward"], f"seed {ep['seed']}"

    out = tmp_path / "py-eval.json"
    got = macacc.evaluate(run, episodes=2, greedy=True, output=out)
    assert json.loads(out.read_text()) == want
    assert got["summary"] == want["summary"] and got["summary"]["sampled"] is False
    with pytest.raises(ValueError, match=r"init_range is a platoon setting"):
        macacc.evaluate(run, init_range=(2.5, 3.5))


def test_info_keys_mid_episode_copies_and_image(cache):
    import copy
    import pickle

    from macacc._render import CELL, PHASE_COLOURS

    env = atsc_v0.parallel_env(episode_steps=SHORT, cache_dir=cache, inputs="fingerprints", render_mode="rgb_array")
    _, infos = env.reset(seed=8)
    assert all(i == {"seed": 8, "t": 0} for i in infos.values())
    rng = np.random.default_rng(3)
    for t in range(1, 5):
        _, _, _, _, infos = env.step({a: int(rng.integers(5)) for a in env.agents})
        assert all(i == {"seed": 8, "t": t} for i in infos.values())
        env.set_fingerprints({a: rng.dirichlet(np.ones(5)) for a in env.agents})
    # Mid-episode copies: a SUMO each, replayed to step 4.
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    pids = {env.sumo_pid} | {tw.sumo_pid for tw in twins}
    assert len(pids) == 3 and all(alive(p) for p in pids)
    assert all(tw.t == 4 and tw.agents == env.agents for tw in twins)
    while env.agents:
        actions = {a: int(rng.integers(5)) for a in env.agents}
        want = env.step(actions)
        for tw in twins:
            got = tw.step(actions)
            for w, g in zip(want, got):
                assert w.keys() == g.keys()
                for k in w:
                    np.testing.assert_array_equal(w[k], g[k])
    assert all(tw.agents == [] for tw in twins)
    # The image: intersection nt1 (top left) in its last phase's colour.
    img = env.render()
    assert img.shape == (5 * CELL, 5 * CELL, 3) and img.dtype == np.uint8
    assert tuple(img[CELL // 2, CELL // 2]) == PHASE_COLOURS[actions["nt1"]]
    # A copy between episodes starts no SUMO until its reset.
    fresh = pickle.loads(pickle.dumps(env))
    assert fresh.sumo_pid is None and fresh.agents == []
    fresh.reset()
    assert fresh.sumo_pid is not None and fresh.t == 0
    fresh.close()
    env.close()
