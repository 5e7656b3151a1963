"""macacc's environments as BenchMARL tasks (needs ``benchmarl`` and
``torchrl``, which ``import macacc`` does not).

Example (a few hundred frames of MAPPO on the 4-vehicle catchup platoon)::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from macacc.benchmarl import MacaccTask

    task = MacaccTask.CACC.get_task({"scenario": "catchup", "vehicles": 4})
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = 600
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
               model_config=MlpConfig.get_from_yaml(), seed=0, config=cfg).run()

A task's config is the keyword arguments of :func:`macacc.cacc_v0.parallel_env`
(``CACC``) or :func:`macacc.atsc_v0.parallel_env` (``ATSC``); the defaults
are :data:`DEFAULTS`, and :meth:`MacaccTask.get_from_yaml` reads a YAML file
of the same keys (``macacc/conf/cacc.yaml`` is one).
"""

from __future__ import annotations

import copy
from typing import Callable, Dict, List, Optional

from benchmarl.environments.common import Task, TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper

__all__ = ["MacaccTask", "MacaccClass", "DEFAULTS"]

#: Each task's default config (the envs' own defaults, spelled out).
DEFAULTS: Dict[str, dict] = {
    "CACC": {"scenario": "catchup", "vehicles": 8},
    "ATSC": {},
}


class MacaccClass(TaskClass):
    """A macacc env behind TorchRL's ``PettingZooWrapper``: one group of
    agents, categorical (discrete) actions, the env's global state."""

    def get_env_fun(
        self,
        num_envs: int,
        continuous_actions: bool,
        seed: Optional[int],
        device,
    ) -> Callable[[], EnvBase]:
        config = copy.deepcopy(self.config)
        name = self.name

        def make() -> EnvBase:
            from . import atsc_v0, cacc_v0

            from torchrl.envs.utils import MarlGroupMapType

            module = cacc_v0 if name == "CACC" else atsc_v0
            return PettingZooWrapper(
                env=module.parallel_env(**config),
                categorical_actions=True,
                use_mask=True,
                return_state=True,
                # One group: "vehicle" on the platoon, "agents" on the grid
                # (whose names nt1..nt25 carry no group prefix).
                group_map=None if name == "CACC" else MarlGroupMapType.ALL_IN_ONE_GROUP,
                device=device,
                seed=seed,
            )

        return make

    def get_env_transforms(self, env: EnvBase) -> list:
        # The envs' float64 observations and rewards, as BenchMARL's
        # float32 networks take them.
        from torchrl.envs import DoubleToFloat

        return [DoubleToFloat()]

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(env._env.max_cycles)

    def group_map(self, env: EnvBase) -> Dict[str, List[str]]:
        return env.group_map

    def _only(self, env: EnvBase, keep: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            g = spec[group]
            for key in list(g.keys()):
                if key != keep:
                    del g[key]
            if keep != "observation" and g.is_empty():
                del spec[group]
        if "state" in spec.keys():
            del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "observation")

    def info_spec(self, env: EnvBase) -> Optional[Composite]:
        spec = self._only(env, "info")
        return None if spec.is_empty() else spec

    def state_spec(self, env: EnvBase) -> Optional[Composite]:
        if "state" in env.observation_spec.keys():
            return Composite({"state": env.observation_spec["state"].clone()})
        return None

    def action_mask_spec(self, env: EnvBase) -> Optional[Composite]:
        spec = self._only(env, "action_mask")
        return None if spec.is_empty() else spec

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "macacc"


class MacaccTask(Task):
    """macacc's tasks: ``CACC`` (the platoon) and ``ATSC`` (the SUMO grid)."""

    CACC = None
    ATSC = None

    @staticmethod
    def associated_class():
        return MacaccClass

    def get_task(self, config: Optional[dict] = None) -> TaskClass:
        """The task with ``config`` (missing keys from :data:`DEFAULTS`)."""
        return MacaccClass(name=self.name, config={**DEFAULTS[self.name], **(config or {})})

    def get_from_yaml(self, path: Optional[str] = None) -> TaskClass:
        """The task with the config of the YAML file ``path`` (default: the
        package's ``conf/<task>.yaml``)."""
        import os

        import yaml

        if path is None:
            path = os.path.join(os.path.dirname(__file__), "conf", f"{self.name.lower()}.yaml")
        with open(path) as f:
            config = yaml.safe_load(f) or {}
        return self.get_task(config)
