"""robocluster: the robotic-cluster mission of Gautier, Laurent and Diguet (IEEE T-ASE 2022) as a
Gymnasium environment.

One step is one auction of the fleet's auctioneer. The observation is the 43-feature state vector
(``Box(0, 1, (43,), float32)``), the action how many tasks of each type to keep and the two
battery thresholds (``MultiDiscrete([9, 9, 7, 7, 7, 7, 6])``), the reward the team reward the
project's own learners train on. The simulator is the project's Rust code (``robocluster._core``):
a mission run here is, bit for bit, the mission ``robocluster evaluate`` runs with the same seed.

    import gymnasium as gym, robocluster
    env = gym.make("robocluster/Mission-v0", set=1)
    obs, info = env.reset(seed=1)          # episode k after reset(seed=S): mission k of evaluate --seed S
    obs, reward, terminated, truncated, info = env.step(robocluster.MarketPolicy()(obs))

``VecMissionEnv`` steps N missions in one call (Rust threads, numpy in and out);
``MarketPolicy``, ``StaticPolicy`` and ``tune_static`` are the project's static baselines.
"""

from __future__ import annotations

import numbers
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _core
from ._core import STATE_LEN, SUB_ACTIONS, derive_seed, summarize, wilson95, write_results

__all__ = [
    "MissionEnv",
    "VecMissionEnv",
    "MarketPolicy",
    "StaticPolicy",
    "tune_static",
    "derive_seed",
    "summarize",
    "wilson95",
    "write_results",
    "STATE_LEN",
    "SUB_ACTIONS",
    "MARKET_ACTION",
]
__version__ = _core.__version__
#: The Market auction's action (keep every task, no threshold), as levels.
MARKET_ACTION = list(_core.MARKET_ACTION)

_SEED_LIMIT = 2**64


def _check_seed(seed: Any, what: str = "seed") -> int | None:
    """None, or an int in [0, 2**64), else ValueError/TypeError naming `what`."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"{what} must be an int in [0, 2**64) or None, got {type(seed).__name__}")
    seed = int(seed)
    if not 0 <= seed < _SEED_LIMIT:
        raise ValueError(f"{what} must be an int in [0, 2**64), got {seed}")
    return seed


def _observation_space() -> spaces.Box:
    return spaces.Box(0.0, 1.0, (STATE_LEN,), np.float32)


def _action_space() -> spaces.MultiDiscrete:
    return spaces.MultiDiscrete(np.array(SUB_ACTIONS, dtype=np.int64))


class MissionEnv(gym.Env):
    """One mission per episode, one auction per step.

    Args:
        set: task set of Table VIII (1, 2 or 3); None keeps the config's (or 1).
        battery_wh: each USV's battery in Wh (Table VI: 325); None keeps the config's.
        config: None (the paper's settings), a path to a TOML settings file
            (``robocluster config --default`` prints one) or a dict of its keys.
        seed: the episode stream's seed when the first ``reset()`` is given none.
        reward: None, or a dict overriding the reward weights (``progress``, ``time``,
            ``min_battery``, ``success``, ``failure``; docs/model.md, "Reward").

    Seeding: after ``reset(seed=S)``, episode k (counted from that reset, k = 0, 1, ...) is the
    mission seeded ``derive_seed(S, k)``, which is mission k of ``robocluster evaluate --seed S``.
    ``reset(options={"mission_seed": M})`` runs the mission seeded M itself.

    ``terminated`` is true when the mission succeeds or a battery empties, ``truncated`` when it
    reaches the iteration cap. ``info`` holds ``episode_index``, ``mission_seed``, ``iteration``,
    ``auctions`` and ``min_battery`` (the fleet's lowest battery fraction) at every step, and
    ``metrics`` at the last: the mission's row exactly as ``robocluster evaluate --out`` writes it.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        set: int | None = 1,
        battery_wh: float | None = 325.0,
        config: Any = None,
        seed: int | None = None,
        reward: dict | None = None,
        render_mode: str | None = None,
    ):
        if render_mode is not None:
            raise ValueError(f"MissionEnv renders nothing: render_mode must be None, got {render_mode!r}")
        self._initial_seed = _check_seed(seed)
        self._core = _core.CoreEnv(set, battery_wh, config, reward)
        self.observation_space = _observation_space()
        self.action_space = _action_space()
        self.render_mode = None

    @property
    def settings(self) -> dict:
        """The mission settings in force (the TOML settings file's keys)."""
        return self._core.settings

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = _check_seed(seed)
        mission_seed = _mission_seed(options)
        if seed is None and not self._core.seeded and self._initial_seed is not None:
            seed = self._initial_seed
        super().reset(seed=seed)
        if mission_seed is not None:
            return self._core.reset_to_mission(mission_seed)
        if seed is not None:
            self._core.seed(seed)
        elif not self._core.seeded:
            self._core.seed(int(self.np_random.integers(0, 2**63)))
        return self._core.reset()

    def step(self, action):
        return self._core.step(action)

    def mission_row(self) -> dict | None:
        """The running mission's row (``outcome`` is ``"running"`` until it ends), or None."""
        return self._core.row()


def _mission_seed(options: dict | None) -> int | None:
    if options is None:
        return None
    if not isinstance(options, dict):
        raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
    unknown = set(options) - {"mission_seed"}
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(map(str, unknown))}: the only option is 'mission_seed'")
    return _check_seed(options.get("mission_seed"), "options['mission_seed']")


class VecMissionEnv(VectorEnv):
    """``num_envs`` missions stepped in one call, in parallel in Rust (numpy in and out).

    Sub-environment i is a ``MissionEnv`` seeded with the i-th seed: ``reset(seed=S)`` gives
    environment i the seed ``S + i`` (Gymnasium's rule), ``reset(seed=[S0, S1, ...])`` one seed
    each. Episodes restart in the step that ends them (``AutoresetMode.SAME_STEP``): the
    observation returned is the new episode's first; the ended episode's last observation and
    its row are in ``infos["final_obs"]`` and ``infos["final_info"]["metrics"]`` (with the masks
    ``infos["_final_obs"]``, ``infos["_final_info"]``). ``infos["episode_index"]`` and
    ``infos["mission_seed"]`` give each environment's episode after the step.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        set: int | None = 1,
        battery_wh: float | None = 325.0,
        config: Any = None,
        seed: int | None = None,
        reward: dict | None = None,
        render_mode: str | None = None,
    ):
        if render_mode is not None:
            raise ValueError(f"VecMissionEnv renders nothing: render_mode must be None, got {render_mode!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral):
            raise TypeError(f"num_envs must be an int, got {type(num_envs).__name__}")
        self._initial_seed = _check_seed(seed)
        self._core = _core.CoreVecEnv(int(num_envs), set, battery_wh, config, reward)
        self._reset_once = False
        self.num_envs = int(num_envs)
        self.single_observation_space = _observation_space()
        self.single_action_space = _action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        if options is not None:
            raise ValueError("VecMissionEnv.reset takes no options")
        if seed is None and not self._reset_once and self._initial_seed is not None:
            seed = self._initial_seed
        if seed is None:
            if self._np_random is None:
                super().reset(seed=None)
            seeds = [int(x) for x in self.np_random.integers(0, 2**63, size=self.num_envs)]
        elif isinstance(seed, (list, tuple, np.ndarray)):
            seeds = [_check_seed(s, f"seed[{i}]") for i, s in enumerate(seed)]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} environments")
            super().reset(seed=seeds[0])
        else:
            first = _check_seed(seed)
            seeds = [_check_seed(first + i, f"seed + {i}") for i in range(self.num_envs)]
            super().reset(seed=first)
        obs, episode, mission_seed = self._core.reset(seeds)
        self._reset_once = True
        return obs, self._infos(episode, mission_seed)

    def step(self, actions):
        obs, rewards, terminated, truncated, episode, mission_seed, finals = self._core.step(actions)
        infos = self._infos(episode, mission_seed)
        if finals:
            n = self.num_envs
            final_obs = np.full(n, None, dtype=object)
            metrics = np.full(n, None, dtype=object)
            mask = np.zeros(n, dtype=bool)
            for i, last_obs, row in finals:
                final_obs[i], metrics[i], mask[i] = last_obs, row, True
            infos["final_obs"], infos["_final_obs"] = final_obs, mask
            infos["final_info"] = {"metrics": metrics, "_metrics": mask.copy()}
            infos["_final_info"] = mask.copy()
        return obs, rewards, terminated, truncated, infos

    def _infos(self, episode, mission_seed) -> dict:
        every = np.ones(self.num_envs, dtype=bool)
        return {"episode_index": episode, "_episode_index": every, "mission_seed": mission_seed, "_mission_seed": every.copy()}


class StaticPolicy:
    """One fixed action at every auction (``robocluster evaluate --method static --action``).

    Call it on an observation (shape (43,)) or a batch (shape (N, 43)); ``predict`` has
    Stable-Baselines3's signature.
    """

    def __init__(self, levels):
        self.levels = np.array(_core.check_action(levels), dtype=np.int64)

    def __call__(self, obs) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape == (STATE_LEN,):
            return self.levels.copy()
        if obs.ndim == 2 and obs.shape[1] == STATE_LEN:
            return np.tile(self.levels, (obs.shape[0], 1))
        raise ValueError(f"observations must have shape ({STATE_LEN},) or (N, {STATE_LEN}), got {obs.shape}")

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return self(obs), state

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.levels.tolist()})"


class MarketPolicy(StaticPolicy):
    """The static Market auction (section VI): keep every task, no battery threshold."""

    def __init__(self):
        super().__init__(MARKET_ACTION)

    def __repr__(self) -> str:
        return "MarketPolicy()"


def tune_static(set=1, battery_wh=325.0, config=None, missions=200, seed=0, passes=3) -> StaticPolicy:
    """The best fixed action by coordinate descent on training seeds (``robocluster tune-static``).

    Returns a ``StaticPolicy`` whose ``search`` attribute holds every trial
    (``{"best", "trials", "passes"}``, the JSON of ``tune-static --out``).
    """
    result = _core.tune_static(set, battery_wh, config, missions, seed, passes)
    policy = StaticPolicy(result["best"]["levels"])
    policy.search = result
    return policy


gym.register(
    id="robocluster/Mission-v0",
    entry_point="robocluster:MissionEnv",
    vector_entry_point="robocluster:VecMissionEnv",
)
