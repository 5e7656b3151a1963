"""Agent-steps per second of K platoons stepped together:
`macacc.cacc_v0.vector_env` (one Rust call per step of all K) against a
batched numpy port of the same dynamics (docs/model.md section 1; arrays
[K, N], the same auto-reset), in one run.

    python python/bench/bench_vector.py [--vehicles 8] [--ks 1,16,256] [--repeats 5] [--seconds 1]

Both step the same pre-generated random actions; each repeat runs about
`--seconds` per env and K. Prints, per K, the median agent-steps/s of
the repeats with their min..max, and the ratio of the medians. First it
checks that the port follows macacc (the same observations to 1e-9 over
a whole episode), so the comparison is of the same work.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from macacc import cacc_v0


class NumpyVectorPlatoon:
    """K catchup platoons of N vehicles in numpy, test reward, own
    observations, collision = termination, NEXT_STEP auto-reset, seeds
    drawn as macacc draws them (``factor_of_seed``)."""

    GAINS = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5]])

    def __init__(self, k, n, factor_of_seed):
        self.k, self.n = k, n
        self.dt, self.T, self.h_min = 0.1, 600, 1.0
        self.h_st, self.h_go, self.v_max = 5.0, 35.0, 30.0
        self.u_min, self.u_max = -2.5, 2.5
        self.h_star, self.v_star = 20.0, 15.0
        self.w_v, self.w_u, self.G = 1.0, 0.1, 1000.0
        # Row r's episodes use seeds r, r + K, r + 2K, ... as vector_env's.
        self.factor_of_seed = factor_of_seed
        self.next_seed = np.arange(k)
        self.h = np.empty((k, n))
        self.v = np.empty((k, n))
        self.u = np.zeros((k, n))
        self.t = np.zeros(k, dtype=int)
        self.needs_reset = np.zeros(k, dtype=bool)

    def _reset_rows(self, rows):
        f = np.array([self.factor_of_seed(int(s)) for s in self.next_seed[rows]])
        self.next_seed[rows] += self.k
        self.h[rows] = self.h_star
        self.h[rows, 0] = self.h_star * f
        self.v[rows] = self.v_star
        self.u[rows] = 0.0
        self.t[rows] = 0

    def vh(self, h):
        ramp = self.v_max / 2 * (1 - np.cos(np.pi * (h - self.h_st) / (self.h_go - self.h_st)))
        return np.where(h <= self.h_st, 0.0, np.where(h < self.h_go, ramp, self.v_max))

    def obs(self):
        v_lead = np.concatenate([np.full((self.k, 1), self.v_star), self.v[:, :-1]], axis=1)
        return np.stack(
            [
                (self.v - self.v_star) / self.v_star,
                np.clip((v_lead - self.v) / 5, -2, 2),
                np.clip((self.vh(self.h) - self.v) / 5, -2, 2),
                (self.h + (v_lead - self.v) * self.dt - self.h_star) / self.h_star,
                self.u / self.u_max,
            ],
            axis=-1,
        )

    def reset(self):
        self._reset_rows(np.arange(self.k))
        self.needs_reset[:] = False
        return self.obs()

    def step(self, actions):
        g = self.GAINS[actions]
        v = self.v
        v_lead = np.concatenate([np.full((self.k, 1), self.v_star), v[:, :-1]], axis=1)
        u_cmd = g[..., 0] * (self.vh(self.h) - v) + g[..., 1] * (v_lead - v)
        v_next = np.clip(v + np.clip(u_cmd, self.u_min, self.u_max) * self.dt, 0, self.v_max)
        lead_next = np.concatenate([np.full((self.k, 1), self.v_star), v_next[:, :-1]], axis=1)
        live = ~self.needs_reset
        h_next = self.h + 0.5 * self.dt * (v_lead + lead_next - v - v_next)
        self.u = np.where(live[:, None], (v_next - v) / self.dt, self.u)
        self.h = np.where(live[:, None], h_next, self.h)
        self.v = np.where(live[:, None], v_next, self.v)
        self.t += live
        collided = live & (self.h < self.h_min).any(axis=1)
        truncated = live & ~collided & (self.t >= self.T)
        dh, dv = self.h - self.h_star, self.v - self.v_star
        r = -(dh * dh) - self.w_v * (dv * dv) - self.w_u * (self.u * self.u)
        r = np.where(collided[:, None], -self.G, np.where(live[:, None], r, 0.0))
        resets = np.flatnonzero(self.needs_reset)
        if len(resets):
            self._reset_rows(resets)
        self.needs_reset = collided | truncated
        return self.obs(), r, collided, truncated


def factor_of_seed(n):
    """macacc's initial-condition factor for a seed (its draw, asked of a
    platoon env: a reset is not what is measured)."""
    env = cacc_v0.parallel_env(vehicles=n)

    def f(seed):
        return env.reset(seed=seed)[1]["vehicle_1"]["init_factor"]

    return f


def rate(step, actions, k, n):
    t0 = time.perf_counter()
    for a in actions:
        step(a)
    return len(actions) * k * n / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=8)
    p.add_argument("--ks", default="1,16,256")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--threads", type=int, default=None, help="vector_env threads (default: one per core)")
    args = p.parse_args()
    n = args.vehicles

    # The port follows macacc: one episode of random actions, K = 4.
    k = 4
    venv = cacc_v0.vector_env(k, vehicles=n)
    obs, infos = venv.reset(seed=0)
    port = NumpyVectorPlatoon(k, n, factor_of_seed(n))
    worst = np.abs(port.reset() - obs).max()
    rng = np.random.default_rng(0)
    for _ in range(1500):  # through collisions, time limits and auto-resets
        a = rng.integers(0, 4, size=(k, n))
        o1 = venv.step(a)[0]
        o2 = port.step(a)[0]
        worst = max(worst, np.abs(o1 - o2).max())
    assert worst < 1e-9, f"the numpy port differs from macacc by {worst}"
    print(f"numpy port follows macacc over 1500 steps of 4 platoons: max |obs diff| = {worst:.1e}")

    print(f"vehicles {n}, {args.repeats} repeats of ~{args.seconds} s; agent-steps/s median (min..max)")
    for k in [int(x) for x in args.ks.split(",")]:
        venv = cacc_v0.vector_env(k, vehicles=n, threads=args.threads)
        _, infos = venv.reset(seed=0)
        port = NumpyVectorPlatoon(k, n, factor_of_seed(n))
        port.reset()
        # Calibrate the step count on macacc's speed, then use it for both.
        probe = [rng.integers(0, 4, size=(k, n)) for _ in range(50)]
        r0 = rate(venv.step, probe, k, n)
        steps = max(100, int(args.seconds * r0 / (k * n)))
        actions = [rng.integers(0, 4, size=(k, n)) for _ in range(min(steps, 2000))]
        reps = max(1, steps // len(actions))
        rates = {"macacc": [], "numpy": []}
        for _ in range(args.repeats):
            for name, step in (("macacc", venv.step), ("numpy", port.step)):
                t0 = time.perf_counter()
                for _ in range(reps if name == "macacc" else max(1, reps // 20)):
                    for a in actions:
                        step(a)
                done = (reps if name == "macacc" else max(1, reps // 20)) * len(actions)
                rates[name].append(done * k * n / (time.perf_counter() - t0))
        med = {m: statistics.median(r) for m, r in rates.items()}
        show = "  ".join(f"{m} {med[m]:,.0f} ({min(r):,.0f}..{max(r):,.0f})" for m, r in rates.items())
        print(f"K={k:<4} {show}  ratio {med['macacc'] / med['numpy']:.1f}x")


if __name__ == "__main__":
    main()
