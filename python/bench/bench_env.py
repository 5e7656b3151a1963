"""Environment steps per second through the PettingZoo API: macacc's Rust
platoon (`macacc.cacc_v0`) against a pure-Python/numpy port of the same
dynamics (docs/model.md section 1) behind the same API, in one run.

    python python/bench/bench_env.py [--vehicles 8] [--steps 200000] [--repeats 5]

Both envs step the same pre-generated random joint actions (dicts built
before timing, so the loop measures the env alone), resetting after every
episode end (a collision ends an episode early; resets are not counted as
steps). Pin to one core with `taskset -c 1`. Prints the median of the
repeats for each env and their ratio.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from macacc import cacc_v0


class NumpyPlatoon:
    """The CACC platoon of docs/model.md section 1 in numpy (catchup or slowdown, test
    or training reward), with the ParallelEnv step/reset dict interface of
    `macacc.cacc_v0` (own observations, collision = termination)."""

    GAINS = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5]])

    def __init__(self, scenario="catchup", vehicles=8, train_reward=False):
        self.n = vehicles
        self.scenario = scenario
        self.train_reward = train_reward
        self.dt, self.T, self.h_min = 0.1, 600, 1.0
        self.h_st, self.h_go, self.v_max = 5.0, 35.0, 30.0
        self.u_min, self.u_max = -2.5, 2.5
        self.h_star, self.v_star = 20.0, 15.0
        self.w_v, self.w_u, self.w_c, self.h_c, self.G = 1.0, 0.1, 5.0, 10.0, 1000.0
        self.possible_agents = [f"vehicle_{i}" for i in range(1, vehicles + 1)]
        self.agents = []

    def vh(self, h):
        ramp = self.v_max / 2 * (1 - np.cos(np.pi * (h - self.h_st) / (self.h_go - self.h_st)))
        return np.where(h <= self.h_st, 0.0, np.where(h < self.h_go, ramp, self.v_max))

    def reset(self, init_factor):
        n = self.n
        self.t = 0
        self.h = np.full(n, self.h_star)
        self.u = np.zeros(n)
        self.v0 = np.full(self.T + 1, self.v_star)
        if self.scenario == "catchup":
            self.v = np.full(n, self.v_star)
            self.h[0] = self.h_star * init_factor
        else:
            self.v = np.full(n, self.v_star * init_factor)
            self.v0[:300] = np.linspace(self.v_star * init_factor, self.v_star, 300)
        self.agents = self.possible_agents[:]
        return self._obs(), {a: {} for a in self.agents}

    def _obs(self):
        v_lead = np.concatenate(([self.v0[self.t]], self.v[:-1]))
        o = np.empty((self.n, 5))
        o[:, 0] = (self.v - self.v_star) / self.v_star
        o[:, 1] = np.clip((v_lead - self.v) / 5, -2, 2)
        o[:, 2] = np.clip((self.vh(self.h) - self.v) / 5, -2, 2)
        o[:, 3] = (self.h + (v_lead - self.v) * self.dt - self.h_star) / self.h_star
        o[:, 4] = self.u / self.u_max
        return dict(zip(self.agents, o))

    def step(self, actions):
        a = np.fromiter((actions[k] for k in self.agents), dtype=np.int64, count=self.n)
        alpha, beta = self.GAINS[a].T
        v_lead = np.concatenate(([self.v0[self.t]], self.v[:-1]))
        u_cmd = alpha * (self.vh(self.h) - self.v) + beta * (v_lead - self.v)
        v_next = np.clip(self.v + np.clip(u_cmd, self.u_min, self.u_max) * self.dt, 0, self.v_max)
        self.u = (v_next - self.v) / self.dt
        v_lead_next = np.concatenate(([self.v0[self.t + 1]], v_next[:-1]))
        self.h = self.h + 0.5 * self.dt * (v_lead + v_lead_next - self.v - v_next)
        self.v = v_next
        self.t += 1
        collided = bool((self.h < self.h_min).any())
        if collided:
            r = np.full(self.n, -self.G)
        else:
            dh, dv = self.h - self.h_star, self.v - self.v_star
            r = -(dh * dh) - self.w_v * (dv * dv) - self.w_u * (self.u * self.u)
            if self.train_reward:
                s = np.minimum(self.h - self.h_c, 0)
                r = r - self.w_c * (s * s)
        truncated = not collided and self.t >= self.T
        agents = self.agents
        obs = self._obs()
        rewards = dict(zip(agents, r.tolist()))
        terms = dict.fromkeys(agents, collided)
        truncs = dict.fromkeys(agents, truncated)
        infos = {k: {"collided": collided} for k in agents}
        if collided or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos


def run(env, reset, actions, steps):
    """(wall-clock, CPU-time) steps per second of `steps` steps over the
    pre-generated actions. The CPU-time rate is the one-core rate when the
    machine is shared (other processes take wall time, not our CPU time)."""
    k = 0
    reset(env, 0)
    wall, cpu = time.perf_counter(), time.process_time()
    for t in range(steps):
        env.step(actions[t % len(actions)])
        if not env.agents:
            k += 1
            reset(env, k)
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def check_same_dynamics(vehicles, actions):
    """The numpy port follows the Rust env (to 1e-9: numpy's cos may differ
    from libm's by an ulp) on one episode of the benchmark's actions."""
    rust = cacc_v0.parallel_env(vehicles=vehicles, init_factor=2.0)
    port = NumpyPlatoon(vehicles=vehicles)
    o1, _ = rust.reset()
    o2, _ = port.reset(2.0)
    for t in range(600):
        for a in rust.agents:
            assert np.allclose(o1[a], o2[a], rtol=0, atol=1e-9), (t, a, o1[a], o2[a])
        if not rust.agents:
            break
        o1, r1, *_ = rust.step(actions[t])
        o2, r2, *_ = port.step(actions[t])
        assert all(math.isclose(r1[a], r2[a], rel_tol=1e-9, abs_tol=1e-9) for a in r1), (t, r1, r2)
        assert rust.agents == port.agents
    return t


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicles", type=int, default=8)
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--numpy-steps", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    agents = [f"vehicle_{i}" for i in range(1, args.vehicles + 1)]
    actions = [dict(zip(agents, row)) for row in rng.integers(0, 4, size=(6000, args.vehicles)).tolist()]
    steps = check_same_dynamics(args.vehicles, actions)
    print(f"numpy port matches the Rust env over {steps} steps")

    def rust_reset(env, k):
        env.reset(seed=k)

    def port_reset(env, k):
        env.reset(1.5 + (k % 10) / 10)

    rates = {"rust": [], "numpy": []}
    for _ in range(args.repeats):
        rates["rust"].append(run(cacc_v0.parallel_env(vehicles=args.vehicles), rust_reset, actions, args.steps))
        rates["numpy"].append(run(NumpyPlatoon(vehicles=args.vehicles), port_reset, actions, args.numpy_steps))
    med = {}
    for k, v in rates.items():
        for j, clock in enumerate(["wall", "cpu"]):
            xs = [r[j] for r in v]
            med[k, clock] = statistics.median(xs)
            runs = ", ".join(f"{x:,.0f}" for x in xs)
            print(f"{k:>5} {clock:>4}: median {med[k, clock]:,.0f} steps/s  (runs: {runs})")
    for clock in ["wall", "cpu"]:
        print(f"ratio rust/numpy ({clock}): {med['rust', clock] / med['numpy', clock]:.1f}x  ({args.vehicles} vehicles)")


if __name__ == "__main__":
    main()
