"""The traffic-signal grid (docs/model.md section 9) as a PettingZoo ``ParallelEnv``:
25 signalised intersections of a 5x5 grid in a real SUMO, one agent each.

Example::

    from macacc import atsc_v0
    env = atsc_v0.parallel_env()
    obs, infos = env.reset(seed=1)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
    env.close()

SUMO (``sumo`` and ``netconvert``, 1.15 as Debian packages it) must be
installed: ``apt-get install sumo`` on Debian/Ubuntu.
"""

from __future__ import annotations

import json
import os
from typing import Any, Optional

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from . import _args, _core
from ._render import grid_image

__all__ = ["parallel_env", "env", "AtscParallelEnv", "PHASES"]

#: SUMO's largest seed (its --seed is a C int).
MAX_SEED = 2**31 - 1

#: The five phases an agent chooses from: the signal states of its 12
#: links (north, east, south, west approach; right, straight, left).
PHASES = (
    "GGgrrrGGgrrr",
    "rrrGrGrrrGrG",
    "rrrGGrrrrGGr",
    "rrrGGGrrrrrr",
    "rrrrrrrrrGGG",
)


class AtscParallelEnv(ParallelEnv):
    """Adaptive traffic-signal control on the paper's 5x5 SUMO grid.

    Agent ``ntK`` (K = 1..25, row by row) is an intersection; its action is
    one of the 5 phases of :data:`PHASES`, held for a 5 s step (the first 2 s
    yellow when a green link turns red). Its observation is the wave
    (vehicles within 50 m) of its 12 incoming-lane entries, divided by 5 and
    clipped at 2; its reward is minus the halting vehicles on them. An
    episode is 720 steps (3600 s of traffic with the four time-varying flow
    groups); its end is a truncation, nothing terminates.

    Arguments:
        inputs: each agent's observation (docs/model.md section 2): ``"own"`` (its
            12 waves), ``"neighbours"`` (then each grid neighbour's 12),
            ``"fingerprints"`` (as neighbours, then each neighbour's
            previous action probabilities, set with
            :meth:`set_fingerprints`; uniform after reset), or an
            algorithm name for that algorithm's input.
        record_metrics: record the traffic metrics of every episode
            (average queue, waiting time, trip delay and duration,
            arrivals), available from :attr:`episode_metrics` after the
            last step and in the last step's infos; SUMO then steps second
            by second, a little slower.
        cache_dir: where the network built by ``netconvert`` is cached
            (default ``$XDG_CACHE_HOME/macacc/atsc``); it is built once per
            setting.
        render_mode: ``None``, ``"ansi"`` (:meth:`render` returns text) or
            ``"rgb_array"`` (an ``[H, W, 3]`` uint8 image of the grid: each
            intersection in its phase's colour, a bar of its halting
            vehicles).
        **config: any other key of ``macacc config --env atsc``'s
            ``[atsc]`` table (``episode_steps``, ``peak_flow1``,
            ``peak_flow2``, ``sumo``, ``netconvert``, ``read_timeout_s``,
            ...).

    SUMO. Each ``reset(seed=s)`` starts a fresh SUMO seeded with ``s`` (the
    episode ``macacc simulate --env atsc --seed s`` runs); it is closed at
    the episode's last step, by :meth:`close`, at the next reset, and when
    the env is garbage-collected. A step is one call into Rust (one TraCI
    round trip), and it releases the GIL while SUMO simulates.

    Infos. Every agent's info holds the same keys at ``reset`` and at
    every ``step``: ``seed`` (the episode's) and ``t`` (steps taken). The
    traffic metrics are :attr:`episode_metrics`, not an info key.

    Copies. The env pickles and ``copy.deepcopy``-s: the copy is rebuilt
    from the settings with a SUMO of its own; a copy made mid-episode starts
    its SUMO with the episode's seed and replays the episode's actions (and
    fingerprints), so it continues as the original would (SUMO is
    deterministic for a seed). Replaying costs about the episode's steps so far.
    """

    metadata = {"name": "atsc_v0", "render_modes": ["ansi", "rgb_array"], "is_parallelizable": True, "render_fps": 4}

    def __init__(
        self,
        inputs: str = "own",
        record_metrics: bool = False,
        cache_dir: Optional[str] = None,
        render_mode: Optional[str] = None,
        **config: Any,
    ):
        _args.check_choice("render_mode", "None" if render_mode is None else render_mode, ("None", "ansi", "rgb_array"))
        if not isinstance(inputs, str):
            raise ValueError(f"inputs {inputs!r}: allowed a string (own, neighbours, fingerprints, or an algorithm name)")
        config = _args.plain(dict(config), "atsc")
        #: The constructor's arguments: what a copy is rebuilt from.
        self._settings = dict(
            config,
            inputs=inputs,
            record_metrics=bool(record_metrics),
            cache_dir=None if cache_dir is None else os.fspath(cache_dir),
            render_mode=render_mode,
        )
        #: The running episode as a copy replays it: its seed and every
        #: step's actions and fingerprints, in order (None between episodes).
        self._episode: Optional[dict] = None
        self._next_seed = 0
        self._core = _core.AtscCore(
            json.dumps(config),
            inputs,
            bool(record_metrics),
            None if cache_dir is None else os.fspath(cache_dir),
        )
        self.render_mode = render_mode
        self.possible_agents = list(self._core.agent_names)
        self.agents = []
        #: The resolved environment configuration.
        self.config = json.loads(self._core.config_json())
        self.max_cycles = self._core.episode_steps
        #: Each agent's grid neighbours (agent names).
        self.neighbours = {
            a: [self.possible_agents[j] for j in nbrs]
            for a, nbrs in zip(self.possible_agents, self._core.neighbours)
        }
        n_actions = self._core.n_actions
        # Waves are >= 0 and clipped at clip_wave; fingerprints are in [0, 1].
        high = max(float(self.config["clip_wave"]), 1.0)
        self.observation_spaces = {
            a: gymnasium.spaces.Box(0.0, high, shape=(d,), dtype=np.float64)
            for a, d in zip(self.possible_agents, self._core.input_dims)
        }
        self.action_spaces = {a: gymnasium.spaces.Discrete(n_actions) for a in self.possible_agents}
        n = len(self.possible_agents)
        self.state_space = gymnasium.spaces.Box(
            0.0, float(self.config["clip_wave"]), shape=(12 * n,), dtype=np.float64
        )
        self._step = self._core.step

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        return self.action_spaces[agent]

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        # No option is read; PettingZoo's api test passes one.
        if seed is None:
            seed = self._next_seed
        elif not _args.is_int(seed) or not 0 <= int(seed) <= MAX_SEED:
            raise ValueError(f"seed {seed!r} is out of range: SUMO takes seeds in 0..={MAX_SEED}")
        seed = int(seed)
        obs, infos = self._core.reset(seed)
        # SUMO's seeds are C ints: the sequence wraps as the core's does.
        self._next_seed = (seed + 1) % (MAX_SEED + 1)
        self._episode = {"seed": seed, "events": []}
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
            self._episode = None
        elif self._episode is not None:
            self._episode["events"].append(("step", [int(actions[a]) for a in self.possible_agents]))
        return out

    @property
    def episode_metrics(self) -> Optional[dict]:
        """The traffic metrics of the last finished episode (with
        ``record_metrics=True``): ``avg_queue`` (vehicles per lane entry),
        ``avg_wait_s``, ``arrived``, ``avg_trip_duration_s``,
        ``avg_trip_delay_s``, ``avg_trip_wait_s``, ``seconds``."""
        m = self._core.metrics_json()
        return None if m is None else json.loads(m)

    def set_fingerprints(self, probs: dict) -> None:
        """Each agent's action probabilities at this step (a float64 array
        of 5 values per agent), shown to its neighbours in the next
        observation when ``inputs`` includes fingerprints."""
        self._core.set_fingerprints(probs)
        if self._episode is not None:
            copied = {k: np.array(v, dtype=np.float64) for k, v in probs.items()}
            self._episode["events"].append(("fingerprints", copied))

    def state(self) -> np.ndarray:
        """Global state: every intersection's 12 normalised waves, nt1 first."""
        return self._core.state()

    def render(self):
        """Each intersection's phase and halting vehicles: text
        (``render_mode="ansi"``), an image (``"rgb_array"``), or, with no
        render mode, ``None`` after a warning."""
        if self.render_mode == "rgb_array":
            return grid_image(self._core.last_actions, self._core.last_halting, int(self.config["grid"]))
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: give render_mode='ansi' or 'rgb_array'")
            return None
        return self._core.render()

    def close(self) -> None:
        """Stop the episode's SUMO (the env can be reset again)."""
        self._core.close()
        self.agents = []
        self._episode = None

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_core", "_step")}

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        self.__init__(**state["_settings"])
        episode = state.pop("_episode")
        self.__dict__.update(state)
        if episode is not None:
            # A SUMO of the copy's own, brought to the original's step.
            next_seed = self._next_seed
            self.reset(seed=episode["seed"])
            for kind, value in episode["events"]:
                if kind == "step":
                    self.step(dict(zip(self.possible_agents, value)))
                else:
                    self.set_fingerprints(value)
            self._next_seed = next_seed
            self.agents = state["agents"]

    @property
    def t(self) -> int:
        """Steps taken in the current episode."""
        return self._core.t

    @property
    def sumo_pid(self) -> Optional[int]:
        """The process id of the running SUMO (None between episodes)."""
        return self._core.sumo_pid

    @property
    def network_dir(self) -> str:
        """The directory of the built network (``exp.sumocfg``)."""
        return os.fspath(self._core.network_dir)


def parallel_env(*args: Any, **kwargs: Any) -> AtscParallelEnv:
    """The traffic grid as a ``ParallelEnv`` (arguments: :class:`AtscParallelEnv`)."""
    return AtscParallelEnv(*args, **kwargs)


def env(**kwargs: Any):
    """The traffic grid as an AEC env (PettingZoo's conversion of :func:`parallel_env`)."""
    return parallel_to_aec(parallel_env(**kwargs))
