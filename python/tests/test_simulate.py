"""A trajectory through the Python env is `macacc simulate`'s CSV for the
same initial factor and actions, to the bit."""

import numpy as np
import pytest

from macacc import cacc_v0

from conftest import read_csv, run_cli


def check_row(row, n, obs, rewards, state, t):
    """CSV row `t` against the env's observation, reward and state dicts,
    exactly (shortest round-trip floats parse back to the same bits)."""
    assert int(row["step"]) == t
    want_state = [float(row[f"{p}_{i}"]) for p in "hvu" for i in range(1, n + 1)]
    assert state.tolist() == want_state, f"state at step {t}"
    for i in range(1, n + 1):
        agent = f"vehicle_{i}"
        want_obs = [float(row[f"o_{i}_{k}"]) for k in range(1, 6)]
        assert obs[agent].tolist() == want_obs, f"obs of {agent} at step {t}"
        if rewards is not None:
            assert rewards[agent] == float(row[f"r_{i}"]), f"reward of {agent} at step {t}"


@pytest.mark.parametrize(
    "scenario,vehicles,factor,policy,collides",
    [
        # These random gains (seeded below) crash this platoon before the
        # time limit, so the collision path is compared too ...
        ("catchup", 8, 2.1234567, "random", True),
        # ... and this one runs to the time limit.
        ("slowdown", 5, 1.3, "random", False),
        # No control: the leader runs into the slowing lead vehicle
        # (see test_api.test_collision_is_a_termination).
        ("slowdown", 3, 1.9, "zeros", True),
    ],
)
def test_trajectory_equals_simulate_csv(tmp_path, macacc_bin, scenario, vehicles, factor, policy, collides):
    rng = np.random.default_rng(20261214)
    if policy == "random":
        actions = rng.integers(0, 4, size=(600, vehicles))
    else:
        actions = np.zeros((600, vehicles), dtype=np.int64)
    path = tmp_path / "actions.txt"
    path.write_text("".join(",".join(str(a) for a in row) + "\n" for row in actions))
    out = tmp_path / "traj.csv"
    run_cli(
        macacc_bin, "simulate", "--scenario", scenario, "--vehicles", str(vehicles),
        "--init-factor", repr(factor), "--actions", str(path), "--output", str(out),
    )
    rows = read_csv(out)

    # simulate records training-mode rewards.
    env = cacc_v0.parallel_env(scenario=scenario, vehicles=vehicles, init_factor=factor, train_reward=True)
    agents = env.possible_agents
    obs, _ = env.reset()
    check_row(rows[0], vehicles, obs, None, env.state(), 0)
    t = 0
    while env.agents:
        t += 1
        obs, rewards, term, trunc, infos = env.step(dict(zip(agents, actions[t - 1].tolist())))
        check_row(rows[t], vehicles, obs, rewards, env.state(), t)
    collided = any(term.values())
    assert collided == collides
    if collided:
        # The CLI's platoon stays frozen to the end of the 60-step batch,
        # every reward -G; this env ended at the collision step.
        assert len(rows) - 1 == 60 * ((t + 59) // 60)
        assert all(float(rows[t][f"r_{i}"]) == -1000.0 for i in range(1, vehicles + 1))
        assert all(float(rows[t - 1][f"r_{i}"]) > -1000.0 for i in range(1, vehicles + 1))
    else:
        assert t == 600 == len(rows) - 1
        assert all(trunc.values())
