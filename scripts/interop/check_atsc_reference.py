#!/usr/bin/env python3
"""Exact-match check of `macacc simulate --env atsc` against the reference
traffic-signal environment (GitHub cts198859/deeprl_network,
envs/large_grid_env.py + envs/atsc_env.py) on the same SUMO, seed and actions.

README
------
A manual check, not part of `cargo test` or CI. It needs SUMO (Debian:
`apt-get install sumo`, which also ships Python traci/sumolib), a Python with
numpy, pandas, matplotlib, seaborn, traci and sumolib of the same SUMO
version, the macacc binary, and a copy of the reference repository whose
network the user has built with the reference's own builder, e.g.:

    python3 -m venv /tmp/atscvenv
    /tmp/atscvenv/bin/pip install numpy pandas matplotlib seaborn \
        traci==1.15.0 sumolib==1.15.0
    mkdir -p /tmp/refnet && git -C /path/to/deeprl_network archive HEAD | tar -x -C /tmp/refnet
    (cd /tmp/refnet/envs/large_grid_data && /tmp/atscvenv/bin/python build_file.py)
    cargo build --release
    /tmp/atscvenv/bin/python scripts/interop/check_atsc_reference.py \
        --reference /tmp/refnet --macacc ./target/release/macacc \
        --seeds 12,13,10000 --steps 120

This script does not fetch or build anything: it copies the user's built
`envs/large_grid_data` to a temporary directory (the reference writes its
route and configuration files into its data directory, and its detectors
write a per-second file there), writes a random actions file (or uses
`--actions FILE`), and for every seed

1. runs `macacc simulate --env atsc --seed S --actions FILE --output A.csv`;
2. runs the reference `LargeGridEnv` in this process with the settings of
   the reference's `config/config_ia2c_grid.ini` (data path pointed at the
   copy, agent `greedy` so that the state is the node's own wave), seeded
   with S: `reset()` then one `step(actions)` per line, recording the
   per-node rewards (test mode, i.e. not the training transformation) and
   every node's `wave_state`, row 0 right after reset with rewards 0;
3. compares the two tables cell by cell as numbers (exact equality), and
   prints the number of cells compared and the mismatches.

Exit status 0 when every cell of every seed matches.
"""

import argparse
import configparser
import csv
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile

N_AGENTS = 25
OBS = 12


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_actions(path, steps, seed):
    rng = random.Random(seed)
    with open(path, "w") as f:
        for _ in range(steps):
            f.write(",".join(str(rng.randrange(5)) for _ in range(N_AGENTS)) + "\n")


def read_actions(path):
    with open(path) as f:
        return [[int(x) for x in line.split(",")] for line in f if line.strip()]


def header():
    h = ["step"] + ["r_%d" % i for i in range(1, N_AGENTS + 1)]
    for i in range(1, N_AGENTS + 1):
        h += ["o_%d_%d" % (i, k) for k in range(1, OBS + 1)]
    return h


def run_reference(ref, data_dir, seed, actions, work):
    sys.path.insert(0, ref)
    from envs.large_grid_env import LargeGridEnv  # the user's reference copy

    cfg = configparser.ConfigParser()
    cfg.read(os.path.join(ref, "config", "config_ia2c_grid.ini"))
    env_cfg = cfg["ENV_CONFIG"]
    env_cfg["data_path"] = data_dir + "/"
    env_cfg["agent"] = "greedy"
    env_cfg["seed"] = str(seed)
    # LargeGridEnv uses port 8000 + port; pick a free one.
    port = free_port() - 8000
    env = LargeGridEnv(env_cfg, port=port, output_path=work + "/", is_record=False,
                       record_stat=False)
    env.train_mode = True  # reset() then takes env.seed
    env.seed = seed
    env.reset()
    env.train_mode = False  # step() then returns the per-node rewards
    rows = []

    def row(t, rewards):
        r = [t] + [float(x) for x in rewards]
        for name in env.node_names:
            r += [float(x) for x in env.nodes[name].wave_state]
        rows.append(r)

    row(0, [0.0] * N_AGENTS)
    for t, a in enumerate(actions, start=1):
        _, reward, _, _ = env.step(a)
        row(t, reward)
    env.terminate()
    sys.path.remove(ref)
    return rows


def read_csv(path):
    with open(path) as f:
        rd = csv.reader(f)
        h = next(rd)
        return h, [[float(x) for x in r] for r in rd]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True,
                    help="copy of cts198859/deeprl_network with its grid network built")
    ap.add_argument("--macacc", default="./target/release/macacc")
    ap.add_argument("--seeds", default="12,13")
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--actions", help="actions file (default: random, seed --actions-seed)")
    ap.add_argument("--actions-seed", type=int, default=0)
    args = ap.parse_args()
    ref = os.path.abspath(args.reference)
    src = os.path.join(ref, "envs", "large_grid_data")
    if not os.path.isfile(os.path.join(src, "exp.net.xml")):
        sys.exit("%s/exp.net.xml is missing: build the reference network first "
                 "(cd envs/large_grid_data && python build_file.py)" % src)
    work = tempfile.mkdtemp(prefix="atsc-check-")
    try:
        data = os.path.join(work, "large_grid_data")
        shutil.copytree(src, data)
        act_path = args.actions or os.path.join(work, "actions.txt")
        if not args.actions:
            write_actions(act_path, args.steps, args.actions_seed)
        actions = read_actions(act_path)
        total = bad = 0
        for seed in [int(s) for s in args.seeds.split(",")]:
            out = os.path.join(work, "macacc_%d.csv" % seed)
            subprocess.run([args.macacc, "simulate", "--env", "atsc", "--seed", str(seed),
                            "--actions", act_path, "--output", out], check=True)
            h, mine = read_csv(out)
            if h != header():
                sys.exit("unexpected macacc CSV header")
            theirs = run_reference(ref, data, seed, actions, work)
            if len(mine) != len(theirs):
                print("seed %d: %d rows vs the reference's %d" % (seed, len(mine), len(theirs)))
                bad += 1
            cells = mism = 0
            for a, b in zip(mine, theirs):
                for j, (x, y) in enumerate(zip(a, b)):
                    cells += 1
                    if x != y:
                        mism += 1
                        if mism <= 10:
                            print("  seed %d step %d %s: macacc %r reference %r"
                                  % (seed, int(a[0]), h[j], x, y))
            print("seed %d: %d cells compared, %d mismatches" % (seed, cells, mism))
            total += cells
            bad += mism
        print("total: %d cells compared, %d mismatches" % (total, bad))
        return 0 if bad == 0 else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
