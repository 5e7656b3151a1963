"""macacc from Python: the CACC platoon as a PettingZoo environment, and
macacc's trainer, evaluation and trained policies.

- :func:`macacc.cacc_v0.parallel_env` -- the platoon of SPEC section 1 as a
  PettingZoo ``ParallelEnv`` (one agent per vehicle, ``vehicle_1`` leads).
- :func:`load_policy` -- a trained run's greedy joint policy (the actions of
  ``macacc simulate --policy DIR``).
- :func:`train`, :func:`evaluate` -- ``macacc train`` / ``macacc evaluate``
  as functions, writing the same files.

Everything runs in the Rust library (``macacc._core``); a Rust error arrives
as ``ValueError`` (a bad argument) or ``RuntimeError`` with the Rust message.

TODO(issue 15): ``macacc.atsc_v0``, the SUMO traffic-signal grid of SPEC
section 9 as a ParallelEnv owning its SUMO process, once the Rust
environment exists.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping, Optional, Sequence, Union

from . import _core
from . import cacc_v0

__all__ = ["cacc_v0", "load_policy", "Policy", "train", "evaluate"]
__version__ = _core.__version__

PathLike = Union[str, "os.PathLike[str]"]


class Policy:
    """The greedy joint policy of a trained run (see :func:`load_policy`).

    ``act`` chooses every agent's argmax action from a PettingZoo
    observation dict of :mod:`macacc.cacc_v0` (any ``inputs=``: the policy
    reads each agent's own observation, the first 5 values, and builds the
    run algorithm's inputs itself). The policies' recurrent states,
    fingerprints and messages live in this object: call :meth:`reset` at
    every episode start and :meth:`act` once per step, in order.
    """

    def __init__(self, run_dir: PathLike):
        self._core = _core.PolicyCore(os.fspath(run_dir))
        #: The run's resolved configuration (``config.toml`` as a dict).
        self.config: dict = json.loads(self._core.config_json())

    def env_kwargs(self) -> dict:
        """Keyword arguments of :func:`macacc.cacc_v0.parallel_env` for the
        run's own platoon."""
        return dict(self.config["env"])

    def reset(self) -> None:
        """Episode start."""
        self._core.reset()

    def act(self, obs: Mapping[str, Any], state: Any = None) -> dict:
        """The greedy joint action ``{agent: action}`` for this step.

        ``state`` (e.g. the env's ``state()``) is accepted for trainer
        interfaces that pass it and is not needed: the policy's own state is
        kept in this object.
        """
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
) -> dict:
    """Train a team as ``macacc train`` does, into the run directory
    ``output`` (config.toml, train.csv, checkpoint, model, comm.json).

    ``config`` is a dict shaped like the TOML file (``{"env": {...},
    "train": {...}, "consensus": {...}}``, missing keys take their
    defaults) or the path of a TOML file. ``resume=True`` continues the run
    in ``output`` (``steps`` may raise its total). Returns the run's
    resolved configuration. The GIL is released while training (other
    Python threads run; Ctrl-C is seen only when training returns, and a
    run stopped otherwise resumes from its last checkpoint).
    """
    cfg_json = cfg_path = None
    if isinstance(config, Mapping):
        cfg_json = json.dumps(config)
    elif config is not None:
        cfg_path = os.fspath(config)
    out = _core.train(
        os.fspath(output),
        config_json=cfg_json,
        config_path=cfg_path,
        resume=resume,
        steps=steps,
    )
    return json.loads(out)


def evaluate(
    run_dir: PathLike,
    episodes: int = 50,
    *,
    seeds: Optional[Sequence[int]] = None,
    init_range: Optional[Sequence[float]] = None,
    output: Optional[PathLike] = None,
) -> dict:
    """Evaluate a run as ``macacc evaluate`` does (greedy, test-mode
    reward, seeds 2000, 2010, ... unless ``seeds`` is given; ``init_range``
    for the unseen scenarios). Writes the report to ``output`` if given.
    Returns ``{"summary": ..., "episodes": [...],
    "overlapping_training_seed": ...}``. The GIL is released meanwhile.
    """
    import warnings

    out = json.loads(
        _core.evaluate(
            os.fspath(run_dir),
            episodes=episodes,
            seeds=None if seeds is None else list(seeds),
            init_range=None if init_range is None else list(init_range),
            output=None if output is None else os.fspath(output),
        )
    )
    s = out.get("overlapping_training_seed")
    if s is not None:
        warnings.warn(f"evaluation seed {s} was also a training seed of this run")
    return out
