"""The CACC platoon (docs/model.md section 1) as a PettingZoo ``ParallelEnv``.

Example::

    from macacc import cacc_v0
    env = cacc_v0.parallel_env(scenario="catchup", vehicles=8)
    obs, infos = env.reset(seed=1)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
"""

from __future__ import annotations

import json
from typing import Any, Optional, Sequence

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from . import _core

__all__ = ["parallel_env", "env", "CaccParallelEnv"]


class CaccParallelEnv(ParallelEnv):
    """N vehicles behind a virtual lead vehicle; agent ``vehicle_i`` chooses
    vehicle i's OVM gains (4 discrete actions, docs/model.md section 1).

    Arguments:
        scenario: ``"catchup"`` or ``"slowdown"``.
        vehicles: number of vehicles (agents), >= 1.
        init_factor: a fixed initial-condition factor (catchup a: the
            leader's headway is h* a; slowdown b: every speed is v* b) for
            every episode; ``None`` draws it from ``init_range`` with the
            reset's seed, as ``macacc`` training and evaluation do.
        init_range: ``(lo, hi)`` of the drawn factor (default 1.5, 2.5;
            the unseen variants use 2.5, 3.5 / 0.5, 1.5).
        train_reward: include the safety term ``-w_c min(h - h_c, 0)^2``
            (training mode); ``False`` gives the evaluation reward.
        inputs: each agent's observation (docs/model.md section 2): ``"own"`` (its
            own 5 values), ``"neighbours"`` (own, then each chain
            neighbour's 5: 10 or 15 values), ``"fingerprints"`` (as
            neighbours, then each neighbour's previous action
            probabilities, set with :meth:`set_fingerprints`; uniform after
            reset), or an algorithm name (``"ia2c"``, ``"macacc"``,
            ``"fprint"``, ``"consensus"``, ...) for that algorithm's input.
        render_mode: ``None`` or ``"ansi"``; :meth:`render` returns text.
        **config: any other environment constant of ``macacc config``'s
            ``[env]`` table (``dt``, ``episode_steps``, ``n_step``, ``h_min``,
            ``v_star``, ``collision_penalty``, ...).

    Episodes. ``reset(seed=s)`` starts the episode macacc's own training and
    evaluation start for environment seed ``s`` (``reset(seed=None)`` uses
    the seed after the previous reset's, 0 at first). ``options={"init_factor": f}``
    starts from factor f instead. A collision (a headway below h_min) is a
    termination of every agent, with ``info["collided"] = True`` and reward
    ``-G`` for everyone. Unlike macacc's trainer, whose platoon stays frozen
    and keeps returning ``-G`` until the end of the 60-step batch, this env
    ends the episode at the collision step. Reaching ``episode_steps`` (600)
    is a truncation.

    Speed. A step is one call into Rust; it allocates only the returned
    dicts, one float64 array per agent and the info dicts.
    """

    metadata = {"name": "cacc_v0", "render_modes": ["ansi"], "is_parallelizable": True}

    def __init__(
        self,
        scenario: str = "catchup",
        vehicles: int = 8,
        init_factor: Optional[float] = None,
        init_range: Optional[Sequence[float]] = None,
        train_reward: bool = False,
        inputs: str = "own",
        render_mode: Optional[str] = None,
        **config: Any,
    ):
        if render_mode not in (None, "ansi"):
            raise ValueError(f"unknown render_mode {render_mode!r}: allowed None, 'ansi'")
        cfg = dict(config)
        cfg["scenario"] = scenario
        cfg["vehicles"] = vehicles
        if init_range is not None:
            cfg["init_range"] = [float(x) for x in init_range]
        self._core = _core.CaccCore(
            json.dumps(cfg), inputs, bool(train_reward), None if init_factor is None else float(init_factor)
        )
        self.render_mode = render_mode
        self.possible_agents = list(self._core.agent_names)
        self.agents = []
        #: The resolved environment configuration.
        self.config = json.loads(self._core.config_json())
        self.max_cycles = self._core.episode_steps
        n_actions = self._core.n_actions
        self.observation_spaces = {
            a: gymnasium.spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float64)
            for a, d in zip(self.possible_agents, self._core.input_dims)
        }
        self.action_spaces = {a: gymnasium.spaces.Discrete(n_actions) for a in self.possible_agents}
        n = len(self.possible_agents)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(3 * n,), dtype=np.float64)
        self._step = self._core.step

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        return self.action_spaces[agent]

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        # Only "init_factor" is read; other options are ignored, as PettingZoo
        # envs do (its api test passes one).
        factor = (options or {}).get("init_factor")
        factor = None if factor is None else float(factor)
        obs, infos = self._core.reset(seed, factor)
        self.agents = self.possible_agents[:]
        return obs, infos

    def step(self, actions: dict):
        out = self._step(actions)
        if self._core.over:
            self.agents = []
        return out

    def set_fingerprints(self, probs: dict) -> None:
        """Each agent's action probabilities at this step (a float64 array
        of 4 values per agent), shown to its neighbours in the next
        observation when ``inputs`` includes fingerprints."""
        self._core.set_fingerprints(probs)

    def state(self) -> np.ndarray:
        """Global state: headways h_1..h_N [m], speeds v_1..v_N [m/s], the
        last step's accelerations u_1..u_N [m/s^2]."""
        return self._core.state()

    def render(self) -> str:
        """The platoon at the current step as text."""
        return self._core.render()

    def close(self) -> None:
        pass

    @property
    def t(self) -> int:
        """Steps taken in the current episode."""
        return self._core.t

    @property
    def init_factor(self) -> float:
        """The current episode's initial-condition factor."""
        return self._core.init_factor


def parallel_env(*args: Any, **kwargs: Any) -> CaccParallelEnv:
    """The platoon as a ``ParallelEnv`` (arguments: :class:`CaccParallelEnv`)."""
    return CaccParallelEnv(*args, **kwargs)


def env(**kwargs: Any):
    """The platoon as an AEC env (PettingZoo's conversion of :func:`parallel_env`)."""
    return parallel_to_aec(parallel_env(**kwargs))
