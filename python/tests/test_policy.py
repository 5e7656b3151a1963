"""load_policy acts as `macacc simulate --policy`; train and evaluate write
what the CLI writes."""

import json

import pytest

import macacc
from macacc import cacc_v0

from conftest import read_csv, run_cli

STEPS = 1200  # two episodes: a few updates, enough to give varied actions


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny trained runs of an independent-LSTM, a fingerprint and two
    message-passing algorithms, trained through macacc.train."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for alg in ["macacc", "fprint", "commnet", "dial"]:
        cfg = {"env": {"vehicles": 4}, "train": {"algorithm": alg, "steps": STEPS, "seed": 5}}
        resolved = macacc.train(cfg, output=root / alg)
        assert resolved["train"]["algorithm"] == alg and resolved["env"]["vehicles"] == 4
        out[alg] = root / alg
    return out


@pytest.mark.parametrize("alg", ["macacc", "fprint", "commnet", "dial"])
@pytest.mark.parametrize("inputs", ["own", "ia2c"])
def test_load_policy_equals_simulate_policy(tmp_path, macacc_bin, runs, alg, inputs):
    factor = 2.2
    out = tmp_path / "policy.csv"
    run_cli(macacc_bin, "simulate", "--policy", str(runs[alg]), "--init-factor", str(factor), "--output", str(out))
    rows = read_csv(out)

    policy = macacc.load_policy(runs[alg])
    env = cacc_v0.parallel_env(**policy.env_kwargs(), init_factor=factor, inputs=inputs, train_reward=True)
    n = len(env.possible_agents)
    obs, _ = env.reset()
    policy.reset()
    t, seen = 0, set()
    while env.agents:
        actions = policy.act(obs, env.state())
        t += 1
        want = {f"vehicle_{i}": int(rows[t][f"a_{i}"]) for i in range(1, n + 1)}
        assert actions == want, f"step {t}"
        seen.update(actions.values())
        obs, rewards, *_ = env.step(actions)
        assert [rewards[f"vehicle_{i}"] for i in range(1, n + 1)] == [float(rows[t][f"r_{i}"]) for i in range(1, n + 1)]
    assert t >= 60
    # The comparison means something only if the policy's choices vary.
    assert len(seen) > 1, f"{alg} chose only {seen}"
    # A second episode after reset() repeats the first.
    obs, _ = env.reset()
    policy.reset()
    assert policy.act(obs) == {f"vehicle_{i}": int(rows[1][f"a_{i}"]) for i in range(1, n + 1)}


def test_train_writes_what_the_cli_writes(tmp_path, macacc_bin, runs):
    cli = tmp_path / "cli"
    run_cli(
        macacc_bin, "train", "--vehicles", "4", "--algorithm", "commnet",
        "--steps", str(STEPS), "--seed", "5", "--output", str(cli),
    )
    py = runs["commnet"]
    for name in ["config.toml", "train.csv", "model.safetensors", "checkpoint.safetensors", "comm.json"]:
        assert (py / name).read_bytes() == (cli / name).read_bytes(), name


def test_train_resume_and_config_file(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[env]\nvehicles = 2\n[train]\nalgorithm = "ia2c"\nsteps = 600\n')
    resolved = macacc.train(cfg, output=tmp_path / "r")
    # The algorithm's reference values are filled in (docs/model.md section 3:
    # IA2C on catchup gamma_c = 1, reward_norm 800).
    assert resolved["train"]["coop_gamma"] == 1.0 and resolved["train"]["reward_norm"] == 800.0
    more = macacc.train(output=tmp_path / "r", resume=True, steps=1200)
    assert more["train"]["steps"] == 1200
    lines = (tmp_path / "r" / "train.csv").read_text().splitlines()
    assert lines[-1].split(",")[0] == "1200"


def test_train_progress_sees_every_episode(tmp_path, runs):
    rows = []
    cfg = {"env": {"vehicles": 4}, "train": {"algorithm": "commnet", "steps": STEPS, "seed": 5}}
    macacc.train(cfg, output=tmp_path / "p", progress=rows.append)
    # The rows are train.csv's, in order (the run is the fixture's commnet).
    assert (tmp_path / "p" / "train.csv").read_bytes() == (runs["commnet"] / "train.csv").read_bytes()
    want = read_csv(tmp_path / "p" / "train.csv")
    assert [r["step"] for r in rows] == [int(w["step"]) for w in want] == [600, 1200]
    assert [r["reward"] for r in rows] == [float(w["reward"]) for w in want]
    assert all(r["total_steps"] == STEPS for r in rows)


def test_an_exception_in_progress_stops_a_run_that_resumes(tmp_path):
    class Enough(Exception):
        pass

    def stop_after_first(row):
        if row["episode"] == 1:
            raise Enough(row["step"])

    # Five episodes: the stop comes at an episode boundary before the end
    # (the rows of the greedy test episodes may arrive a batch late).
    cfg = {"env": {"vehicles": 4}, "train": {"algorithm": "macacc", "steps": 5 * 600, "seed": 5}}
    macacc.train(cfg, output=tmp_path / "whole")
    with pytest.raises(Enough):
        macacc.train(cfg, output=tmp_path / "s", progress=stop_after_first)
    assert (tmp_path / "s" / "checkpoint.safetensors").is_file()
    assert not (tmp_path / "s" / "model.safetensors").exists()
    macacc.train(output=tmp_path / "s", resume=True)
    for name in ["train.csv", "model.safetensors", "comm.json"]:
        assert (tmp_path / "s" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name

    # An exception with the last rows (the run complete) still propagates.
    def fail_at_the_end(row):
        if row["step"] == STEPS:
            raise Enough(row["step"])

    with pytest.raises(Enough):
        macacc.train({**cfg, "train": {**cfg["train"], "steps": STEPS}}, output=tmp_path / "e", progress=fail_at_the_end)
    assert (tmp_path / "e" / "model.safetensors").is_file()


def test_evaluate_over_a_channel_equals_the_cli(tmp_path, macacc_bin, runs):
    """``channel=`` is ``--channel-toml``: the same report, byte for byte;
    total loss sends every state and loses every one of them."""
    cli = tmp_path / "cli.json"
    run_cli(
        macacc_bin, "evaluate", "--run", str(runs["macacc"]), "--episodes", "2",
        "--channel-toml", 'loss = { model = "independent", p = 0.3 }', "--output", str(cli),
    )
    out = tmp_path / "py.json"
    report = macacc.evaluate(
        runs["macacc"], episodes=2, output=out, channel={"loss": {"model": "independent", "p": 0.3}}
    )
    assert out.read_bytes() == cli.read_bytes()
    assert report["channel"]["loss"]["p"] == 0.3
    lost = macacc.evaluate(runs["macacc"], episodes=1, channel={"loss": {"model": "independent", "p": 1.0}})
    links = [k for flow in lost["channel_stats"] for k in flow["per_link"]]
    assert links and all(k["messages_sent"] > 0 for k in links)
    assert all(k["messages_delivered"] == 0 and k["packets_lost"] == k["packets_sent"] for k in links)
    perfect = macacc.evaluate(runs["macacc"], episodes=1)
    assert "channel" not in perfect and "channel_stats" not in perfect
    with pytest.raises(ValueError, match="channel"):
        macacc.evaluate(runs["macacc"], episodes=1, channel={"loss": {"model": "independent", "p": 1.5}})
    with pytest.raises(ValueError, match="channel"):
        macacc.evaluate(runs["macacc"], episodes=1, channel={"lossy": True})
    with pytest.raises(ValueError, match="mapping"):
        macacc.evaluate(runs["macacc"], episodes=1, channel="loss=0.3")


def test_evaluate_equals_the_cli(tmp_path, macacc_bin, runs):
    cli = tmp_path / "cli.json"
    run_cli(macacc_bin, "evaluate", "--run", str(runs["macacc"]), "--episodes", "3", "--output", str(cli))
    out = tmp_path / "py.json"
    report = macacc.evaluate(runs["macacc"], episodes=3, output=out)
    assert out.read_bytes() == cli.read_bytes()
    want = json.loads(cli.read_text())
    assert report["summary"] == want["summary"] and report["episodes"] == want["episodes"]
    assert [e["seed"] for e in report["episodes"]] == [2000, 2010, 2020]
    assert report["overlapping_training_seed"] is None
    unseen = macacc.evaluate(runs["macacc"], seeds=[7], init_range=(2.5, 3.5))
    assert 2.5 <= unseen["episodes"][0]["init_factor"] < 3.5
