"""macacc from Python: the CACC platoon and the SUMO traffic grid as
PettingZoo environments, and macacc's trainer, evaluation and trained
policies.

- :func:`macacc.cacc_v0.parallel_env` -- the platoon of docs/model.md section 1 as a
  PettingZoo ``ParallelEnv`` (one agent per vehicle, ``vehicle_1`` leads).
- :func:`macacc.atsc_v0.parallel_env` -- the 5x5 traffic-signal grid of
  docs/model.md section 9 on a real SUMO (one agent per intersection, ``nt1`` ..
  ``nt25``); the env owns its SUMO process.
- :func:`load_policy` -- a trained run's greedy joint policy (the actions of
  ``macacc simulate --policy DIR``).
- :func:`train`, :func:`evaluate` -- ``macacc train`` / ``macacc evaluate``
  as functions, writing the same files.

Everything runs in the Rust library (``macacc._core``); a Rust error arrives
as ``ValueError`` (a bad argument) or ``RuntimeError`` with the Rust message.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from . import _args, _core
from . import atsc_v0, cacc_v0

__all__ = ["atsc_v0", "cacc_v0", "load_policy", "Policy", "train", "evaluate", "evaluate_policy"]
__version__ = _core.__version__

PathLike = Union[str, "os.PathLike[str]"]


class Policy:
    """The greedy joint policy of a trained run (see :func:`load_policy`).

    ``act`` chooses every agent's argmax action from a PettingZoo
    observation dict of :mod:`macacc.cacc_v0` or, for a run on the traffic
    grid, :mod:`macacc.atsc_v0` (any ``inputs=``: the policy reads each
    agent's own observation, the first 5 values on the platoon and 12 on the
    grid, and builds the run algorithm's inputs itself). The policies' recurrent states,
    fingerprints and messages live in this object: call :meth:`reset` at
    every episode start and :meth:`act` once per step, in order.
    """

    def __init__(self, run_dir: PathLike):
        self._core = _core.PolicyCore(os.fspath(run_dir))
        #: The run's resolved configuration (``config.toml`` as a dict).
        self.config: dict = json.loads(self._core.config_json())

    @property
    def environment(self) -> str:
        """The run's environment: ``"cacc"`` or ``"atsc"``."""
        return self.config.get("environment", "cacc")

    def env_kwargs(self) -> dict:
        """Keyword arguments of :func:`macacc.cacc_v0.parallel_env` (or,
        for a traffic-grid run, :func:`macacc.atsc_v0.parallel_env`) for the
        run's own environment."""
        if self.environment == "atsc":
            return dict(self.config.get("atsc") or {})
        return dict(self.config["env"])

    def make_env(self, **kwargs: Any):
        """The run's own environment as a PettingZoo ``ParallelEnv``
        (``kwargs`` override :meth:`env_kwargs`)."""
        module = atsc_v0 if self.environment == "atsc" else cacc_v0
        return module.parallel_env(**{**self.env_kwargs(), **kwargs})

    def reset(self) -> None:
        """Episode start."""
        self._core.reset()

    def act(self, obs: Mapping[str, Any], state: Any = None) -> dict:
        """The greedy joint action ``{agent: action}`` for this step.

        ``state`` (e.g. the env's ``state()``) is accepted for trainer
        interfaces that pass it and is not needed: the policy's own state is
        kept in this object.
        """
        if not isinstance(obs, Mapping):
            raise ValueError(f"obs is a {type(obs).__name__}: allowed a dict {{agent: observation array}} of every agent")
        if not isinstance(obs, dict):
            obs = dict(obs)
        return self._core.act(obs)


def load_policy(run_dir: PathLike) -> Policy:
    """The greedy policy of the run in ``run_dir`` (written by
    ``macacc train`` or :func:`train`)."""
    return Policy(run_dir)


def train(
    config: Union[None, Mapping[str, Any], PathLike] = None,
    output: PathLike = "runs/latest",
    *,
    resume: bool = False,
    steps: Optional[int] = None,
    progress: Optional[Callable[[dict], Any]] = None,
) -> dict:
    """Train a team as ``macacc train`` does, into the run directory
    ``output`` (config.toml, train.csv, checkpoint, model, comm.json).

    ``config`` is a dict shaped like the TOML file (``{"env": {...},
    "train": {...}, "consensus": {...}}``, missing keys take their
    defaults) or the path of a TOML file. ``resume=True`` continues the run
    in ``output`` (``steps`` may raise its total). Returns the run's
    resolved configuration. The GIL is released while training (other
    Python threads run).

    ``progress(row)``, if given, is called after every training episode
    with a dict: ``step``, ``total_steps``, ``episode``, ``seed``,
    ``reward`` (the curve's value), ``train_reward``, ``test_collided``,
    ``train_collided``. If it raises, or on Ctrl-C, the run stops after
    writing a checkpoint and the exception propagates; ``train(output=...,
    resume=True)`` then continues to the same result as an uninterrupted
    run. A run killed otherwise resumes from its last checkpoint.
    """
    cfg_json = cfg_path = None
    if isinstance(config, Mapping):
        cfg_json = json.dumps(_args.plain(config, ""))
    elif isinstance(config, (str, os.PathLike)):
        cfg_path = os.fspath(config)
    elif config is not None:
        raise ValueError(f"config is a {type(config).__name__}: allowed None, a dict shaped like config.toml, or a TOML file's path")
    if steps is not None:
        steps = _args.check_int("steps", steps, 1, _args.U64_MAX)
    if progress is not None and not callable(progress):
        raise ValueError(f"progress is a {type(progress).__name__}: allowed None or a function of one dict")
    out = _core.train(
        os.fspath(output),
        config_json=cfg_json,
        config_path=cfg_path,
        resume=resume,
        steps=steps,
        progress=progress,
    )
    return json.loads(out)


def _eval_args(episodes, seeds, init_range):
    """`evaluate`'s and `evaluate_policy`'s shared arguments, checked and
    converted (each error names the argument and what is allowed)."""
    if episodes is not None:
        episodes = _args.check_int("episodes", episodes, 1, 1_000_000)
    if seeds is not None:
        if isinstance(seeds, (str, bytes)) or not isinstance(seeds, (Sequence, np.ndarray)):
            raise ValueError(f"seeds {seeds!r}: allowed None or a list of integers 0..2^64")
        seeds = [_args.check_int("seeds[]", s, 0, _args.U64_MAX) for s in seeds]
    if init_range is not None:
        r = list(init_range) if isinstance(init_range, (Sequence, np.ndarray)) else None
        if r is None or len(r) != 2 or not all(_args.is_real(x) for x in r):
            raise ValueError(f"init_range {init_range!r}: allowed None or two numbers (lo, hi) with 0 < lo <= hi")
        init_range = [float(x) for x in r]
    return episodes, seeds, init_range


def evaluate(
    run_dir: PathLike,
    episodes: Optional[int] = None,
    *,
    seeds: Optional[Sequence[int]] = None,
    init_range: Optional[Sequence[float]] = None,
    output: Optional[PathLike] = None,
    greedy: Optional[bool] = None,
    channel: Optional[Mapping[str, Any]] = None,
) -> dict:
    """Evaluate a run as ``macacc evaluate`` does. The platoon: greedy,
    test-mode reward, ``episodes`` (default 50) seeds 2000, 2010, ...
    unless ``seeds`` is given, ``init_range`` for the unseen scenarios. The
    traffic grid: actions sampled as the reference evaluates
    (``greedy=True`` for argmax actions), ``episodes`` (default 10) seeds
    10000, 20000, ..., with SUMO's traffic metrics. Writes the report to
    ``output`` if given. ``channel`` evaluates over another V2V channel
    than the run trained on: the keys of a ``[channel]`` table
    (docs/channel.md), e.g. ``{"loss": {"model": "independent", "p":
    0.3}}``, as ``macacc evaluate --channel-toml`` takes them; the report
    then has ``channel`` and ``channel_stats``. Returns ``{"summary": ...,
    "episodes": [...], "overlapping_training_seed": ...}``. The GIL is
    released meanwhile.
    """
    import warnings

    episodes, seeds, init_range = _eval_args(episodes, seeds, init_range)
    if greedy is not None and not isinstance(greedy, (bool, np.bool_)):
        raise ValueError(f"greedy {greedy!r}: allowed None, True or False")
    if channel is not None and not isinstance(channel, Mapping):
        raise ValueError(
            f"channel {channel!r}: allowed None or a mapping of [channel] keys "
            "(docs/channel.md), e.g. {'loss': {'model': 'independent', 'p': 0.3}}"
        )
    try:
        channel_json = None if channel is None else json.dumps(dict(channel))
    except (TypeError, ValueError) as e:
        raise ValueError(f"channel: {e} (values must be numbers, strings, booleans or tables)") from None

    out = json.loads(
        _core.evaluate(
            os.fspath(run_dir),
            episodes=episodes,
            seeds=None if seeds is None else list(seeds),
            init_range=None if init_range is None else list(init_range),
            output=None if output is None else os.fspath(output),
            greedy=greedy,
            channel_json=channel_json,
        )
    )
    s = out.get("overlapping_training_seed")
    if s is not None:
        warnings.warn(f"evaluation seed {s} was also a training seed of this run")
    return out


def evaluate_policy(
    policy: Any,
    env: Optional[Mapping[str, Any]] = None,
    episodes: Optional[int] = None,
    *,
    seeds: Optional[Sequence[int]] = None,
    init_range: Optional[Sequence[float]] = None,
) -> dict:
    """Evaluate any policy on the platoon exactly as :func:`evaluate`
    evaluates a macacc run: greedy is up to the policy, test-mode reward,
    seeds 2000, 2010, ... (``episodes``, default 50) unless ``seeds``, the
    same per-episode values and summary (``reward``: the mean per-step
    global reward, a collision's -G steps to the end of its 60-step batch
    included, as macacc's trainer and evaluation count them).

    ``policy`` is a function ``obs -> actions`` (``{agent: own
    observation, 5 float64}`` to ``{agent: int action}``) or an object with
    such an ``act`` method and, optionally, ``reset()`` (called at every
    episode start). ``env`` holds :func:`macacc.cacc_v0.parallel_env`'s
    keyword arguments (``scenario``, ``vehicles``, any ``[env]`` key).
    Returns ``{"summary": ..., "episodes": [...]}``; an exception raised by
    the policy propagates.
    """
    act = getattr(policy, "act", policy)
    if not callable(act):
        raise ValueError(f"policy is a {type(policy).__name__}: allowed a function obs -> actions or an object with act(obs)")
    reset = getattr(policy, "reset", None)
    if reset is not None and not callable(reset):
        reset = None
    kwargs = dict(env or {})
    scenario = kwargs.pop("scenario", "catchup")
    vehicles = kwargs.pop("vehicles", 8)
    for k in ("init_factor", "train_reward", "inputs", "render_mode"):
        if k in kwargs:
            raise ValueError(f"env key `{k}` is not an evaluation setting: allowed scenario, vehicles and [env] keys")
    cfg = cacc_v0._env_config(scenario, vehicles, kwargs.pop("init_range", None), kwargs)
    episodes, seeds, init_range = _eval_args(episodes, seeds, init_range)
    return json.loads(
        _core.evaluate_policy(
            act, json.dumps(cfg), reset=reset, episodes=episodes, seeds=seeds, init_range=init_range
        )
    )
