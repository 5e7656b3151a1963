"""What the Python API adds to a traffic-grid episode: one 3600 s episode
through `macacc.atsc_v0` against the same episode (seed, actions) through
`macacc simulate --env atsc`, interleaved, medians of the repeats.

    python python/bench/bench_atsc.py [--repeats 5] [--steps 720] [--macacc target/release/macacc]

Both run the same SUMO with the same fixed action pattern (every
intersection cycles through the five phases, changing every 4th step), so
SUMO's share is the same; `simulate` also writes its CSV. The network is
built before timing.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from macacc import atsc_v0


def actions(steps: int) -> list:
    return [[(t // 4 + i) % 5 for i in range(25)] for t in range(steps)]


def python_episode(env, acts, seed: int) -> float:
    agents = env.possible_agents
    dicts = [dict(zip(agents, row)) for row in acts]
    t0 = time.perf_counter()
    env.reset(seed=seed)
    for d in dicts:
        env.step(d)
    env.close()
    return time.perf_counter() - t0


def cli_episode(binary: str, path: Path, out: Path, seed: int) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [binary, "simulate", "--env", "atsc", "--seed", str(seed), "--actions", str(path), "--output", str(out)],
        check=True,
        capture_output=True,
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=720)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--macacc", default=str(Path(__file__).resolve().parents[2] / "target/release/macacc"))
    a = ap.parse_args()
    acts = actions(a.steps)
    env = atsc_v0.parallel_env(episode_steps=a.steps)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "actions.txt"
        path.write_text("".join(",".join(map(str, r)) + "\n" for r in acts))
        out = Path(tmp) / "out.csv"
        py, cli = [], []
        for k in range(a.repeats):
            py.append(python_episode(env, acts, a.seed))
            cli.append(cli_episode(a.macacc, path, out, a.seed))
            print(f"repeat {k + 1}: python {py[-1]:.2f} s, simulate {cli[-1]:.2f} s", flush=True)
    mp, mc = statistics.median(py), statistics.median(cli)
    ratios = [p / c for p, c in zip(py, cli)]
    print(
        f"{a.steps} steps: atsc_v0 median {mp:.2f} s ({a.steps / mp:.0f} steps/s), "
        f"simulate median {mc:.2f} s; ratio of medians {mp / mc:.3f}, "
        f"per-repeat ratios {min(ratios):.3f}-{max(ratios):.3f}"
    )


if __name__ == "__main__":
    main()
