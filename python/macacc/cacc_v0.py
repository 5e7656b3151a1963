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

from . import _args, _core
from ._render import platoon_image

__all__ = ["parallel_env", "env", "vector_env", "CaccParallelEnv", "CaccVectorEnv"]

SCENARIOS = ("catchup", "slowdown")
#: The largest platoon (the library's env.vehicles bound).
MAX_VEHICLES = 4096

_DEFAULTS: Optional[dict] = None


def _env_config(scenario: Any, vehicles: Any, init_range: Any, config: dict) -> dict:
    """The ``[env]`` table of the arguments, each checked with an error
    naming it and its allowed values."""
    global _DEFAULTS
    if _DEFAULTS is None:
        _DEFAULTS = json.loads(_core.CaccCore("{}").config_json())
    _args.check_choice("scenario", scenario, SCENARIOS)
    if not _args.is_int(vehicles) or not 1 <= int(vehicles) <= MAX_VEHICLES:
        raise ValueError(
            f"config key `env.vehicles` = {vehicles!r} is out of range: allowed an integer in 1..={MAX_VEHICLES}"
        )
    cfg = _args.plain(dict(config), "env")
    _args.check_types(cfg, _DEFAULTS, "env")
    cfg["scenario"] = scenario
    cfg["vehicles"] = int(vehicles)
    if init_range is not None:
        r = _args.plain(init_range, "env.init_range")
        if not isinstance(r, list) or len(r) != 2 or not all(_args.is_real(x) for x in r):
            raise ValueError(f"init_range {init_range!r}: allowed None or two numbers (lo, hi) with 0 < lo <= hi")
        cfg["init_range"] = [float(x) for x in r]
    return cfg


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
        render_mode: ``None``, ``"ansi"`` (:meth:`render` returns text) or
            ``"rgb_array"`` (:meth:`render` returns an ``[H, W, 3]`` uint8
            image of the road: the virtual lead in white, each vehicle a
            blue block placed by its headways, red once collided, a bar
            above it for its speed).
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

    Infos. Every agent's info holds the same keys at ``reset`` and at
    every ``step``: ``init_factor`` (the episode's factor) and
    ``collided``.

    Copies. The env pickles and ``copy.deepcopy``-s: the copy is rebuilt
    from the settings and carries the whole state (platoon, step, the next
    reset's seed, fingerprints, the action spaces' RNGs), so mid-episode it
    continues exactly as the original would.

    Speed. A step is one call into Rust; it allocates only the returned
    dicts, one float64 array per agent and the info dicts. For many
    platoons at once, :func:`vector_env` steps them all in one call.
    """

    metadata = {"name": "cacc_v0", "render_modes": ["ansi", "rgb_array"], "is_parallelizable": True, "render_fps": 10}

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
        _args.check_choice("render_mode", "None" if render_mode is None else render_mode, ("None", "ansi", "rgb_array"))
        if not isinstance(inputs, str):
            raise ValueError(f"inputs {inputs!r}: allowed a string (own, neighbours, fingerprints, or an algorithm name)")
        factor = _args.check_factor("init_factor", init_factor)
        cfg = _env_config(scenario, vehicles, init_range, config)
        #: The constructor's arguments: what a copy is rebuilt from.
        self._settings = dict(
            cfg,
            init_factor=factor,
            train_reward=bool(train_reward),
            inputs=inputs,
            render_mode=render_mode,
        )
        self._core = _core.CaccCore(json.dumps(cfg), inputs, bool(train_reward), factor)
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
        factor = _args.check_factor("options['init_factor']", (options or {}).get("init_factor"))
        obs, infos = self._core.reset(_args.check_seed(seed), factor)
        self.agents = self.possible_agents[:]
        return obs, infos

    def step(self, actions: dict):
        if not isinstance(actions, dict):
            raise ValueError(
                f"actions is a {type(actions).__name__}: allowed a dict {{agent: int action}} of every agent in env.agents"
            )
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

    def render(self):
        """The platoon at the current step: text (``render_mode="ansi"``),
        an ``[H, W, 3]`` uint8 image (``"rgb_array"``), or, with no
        render mode, ``None`` (Gymnasium's convention) after a warning."""
        if self.render_mode == "rgb_array":
            n = len(self.possible_agents)
            s = self._core.state()
            return platoon_image(s[:n], s[n : 2 * n], self.config)
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: give render_mode='ansi' or 'rgb_array'")
            return None
        return self._core.render()

    def close(self) -> None:
        pass

    def __getstate__(self) -> dict:
        state = {k: v for k, v in self.__dict__.items() if k not in ("_core", "_step")}
        state["_core_state"] = self._core.snapshot()
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        core_state = state.pop("_core_state")
        settings = dict(state["_settings"])
        self.__init__(**settings)
        # The Python-side state (agents, spaces with their RNGs), then the
        # Rust side's.
        self.__dict__.update(state)
        self._core.restore(core_state)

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


class CaccVectorEnv(gymnasium.vector.VectorEnv):
    """K platoons stepped together in one call into Rust (the GIL released,
    split over threads for big batches), as a Gymnasium ``VectorEnv``
    whose every sub-environment is a whole platoon of N agents.

    Shapes: observations ``[K, N, 5]`` float64 (each agent's own
    observation, ``inputs="own"``); actions ``[K, N]`` ints in 0..=3;
    rewards ``[K, N]`` (one per agent: this is a multi-agent env);
    terminations (a collision) and truncations (``episode_steps``) ``[K]``.
    Infos at reset and at every step: ``init_factor`` and ``collided``,
    ``[K]`` arrays each with its ``_``-prefixed mask, all True.

    Auto-reset is Gymnasium's default, ``AutoresetMode.NEXT_STEP``: the
    step after platoon k's episode ended resets it (its actions ignored,
    rewards 0, flags False) and returns its first observation.

    Seeds. ``reset(seed=s)`` starts platoon k from seed ``s + k`` and its
    later episodes from ``s + k + K``, ``s + k + 2K``, ...: every episode
    is the one :func:`parallel_env`'s ``reset(seed=...)`` starts for that
    seed, and no two platoons share one. ``reset(seed=None)`` continues
    each platoon's sequence (platoon k starts at k).
    """

    metadata = {
        "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        num_envs: int,
        scenario: str = "catchup",
        vehicles: int = 8,
        init_factor: Optional[float] = None,
        init_range: Optional[Sequence[float]] = None,
        train_reward: bool = False,
        threads: Optional[int] = None,
        **config: Any,
    ):
        _args.check_int("num_envs", num_envs, 1, 1 << 20)
        if threads is not None:
            _args.check_int("threads", threads, 1, 1024)
        factor = _args.check_factor("init_factor", init_factor)
        cfg = _env_config(scenario, vehicles, init_range, config)
        self._settings = dict(cfg, num_envs=int(num_envs), init_factor=factor, train_reward=bool(train_reward), threads=threads)
        self._core = _core.CaccVecCore(json.dumps(cfg), int(num_envs), bool(train_reward), factor, threads)
        self.config = json.loads(self._core.config_json())
        self.num_envs = int(num_envs)
        self.n_agents = self._core.n_agents
        self.possible_agents = [f"vehicle_{i}" for i in range(1, self.n_agents + 1)]
        k, n = self.num_envs, self.n_agents
        self.single_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(n, 5), dtype=np.float64)
        self.single_action_space = gymnasium.spaces.MultiDiscrete(np.full(n, 4))
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(k, n, 5), dtype=np.float64)
        self.action_space = gymnasium.spaces.MultiDiscrete(np.full((k, n), 4))
        self.render_mode = None
        self._mask = np.ones(k, dtype=bool)

    def _unpack(self, out):
        obs, rew, term, trunc, factor, collided = out
        k, n = self.num_envs, self.n_agents
        infos = {
            "init_factor": factor,
            "_init_factor": self._mask.copy(),
            "collided": collided,
            "_collided": self._mask.copy(),
        }
        return obs.reshape(k, n, 5), rew.reshape(k, n), term, trunc, infos

    def reset(self, *, seed=None, options: Optional[dict] = None):
        """Reset every platoon (see the class's Seeds); ``options=
        {"init_factor": f}`` starts all from factor f. Returns
        ``(obs [K, N, 5], infos)``."""
        k = self.num_envs
        if seed is None:
            seeds = None
        elif _args.is_int(seed):
            s = _args.check_seed(seed)
            seeds = [(s + i) % 2**64 for i in range(k)]
        else:
            seeds = list(seed) if isinstance(seed, (list, tuple, np.ndarray)) else None
            if seeds is None or len(seeds) != k:
                raise ValueError(f"seed {seed!r}: allowed None, an int, or a list of num_envs = {k} ints")
            seeds = [_args.check_seed(x) for x in seeds]
        factor = _args.check_factor("options['init_factor']", (options or {}).get("init_factor"))
        obs, _, _, _, infos = self._unpack(self._core.reset(seeds, factor))
        return obs, infos

    def step(self, actions):
        """Step every platoon with ``actions`` ``[K, N]`` (ints 0..=3).
        Returns ``(obs, rewards, terminations, truncations, infos)``."""
        a = np.asarray(actions)
        if a.dtype.kind not in "iu":
            raise ValueError(f"actions have dtype {a.dtype}: allowed integer arrays of shape (num_envs, vehicles) = ({self.num_envs}, {self.n_agents})")
        if a.shape != (self.num_envs, self.n_agents):
            raise ValueError(f"actions have shape {a.shape}: allowed (num_envs, vehicles) = ({self.num_envs}, {self.n_agents})")
        return self._unpack(self._core.step(np.ascontiguousarray(a, dtype=np.int64).reshape(-1)))

    @property
    def t(self) -> np.ndarray:
        """Each platoon's steps in its current episode."""
        return np.asarray(self._core.t)

    def close_extras(self, **kwargs: Any) -> None:
        pass

    def __getstate__(self) -> dict:
        raise TypeError("a CaccVectorEnv is not picklable: make one in each process with cacc_v0.vector_env(...)")


def vector_env(num_envs: int, *args: Any, **kwargs: Any) -> CaccVectorEnv:
    """``num_envs`` platoons as one Gymnasium ``VectorEnv`` (arguments:
    :class:`CaccVectorEnv`)."""
    return CaccVectorEnv(num_envs, *args, **kwargs)
