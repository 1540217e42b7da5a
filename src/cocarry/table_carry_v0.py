"""PettingZoo entry points for table carrying, following PettingZoo's ``<name>_v<k>`` module
convention::

    from cocarry import table_carry_v0

    env = table_carry_v0.parallel_env(render_mode="rgb_array", map_set="train")
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

- ``parallel_env(**kwargs)``: :class:`~cocarry.sim.multi_agent.TableCarryParallelEnv`, the
  native form (both agents act at once).
- ``raw_env(**kwargs)``: the AEC (turn-taking) form, converted with ``parallel_to_aec`` (which
  adds its own ``OrderEnforcingWrapper``); the table moves once both agents have acted.
- ``env(**kwargs)``: ``raw_env`` with the wrappers PettingZoo puts on its continuous-action
  environments: ``ClipOutOfBoundsWrapper`` (out-of-range forces are clipped with a warning;
  NaN or a wrong shape fail its assertion before reaching the env) and
  ``OrderEnforcingWrapper``.

Keyword arguments are those of ``TableCarryParallelEnv`` (render_mode, map_set, scenario,
params, max_steps, interaction_penalty, render_scale).
"""

from __future__ import annotations

from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from cocarry.sim.multi_agent import TableCarryParallelEnv

__all__ = ["TableCarryParallelEnv", "env", "parallel_env", "raw_env"]


def parallel_env(**kwargs: Any) -> TableCarryParallelEnv:
    return TableCarryParallelEnv(**kwargs)


def raw_env(**kwargs: Any) -> AECEnv:
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs: Any) -> AECEnv:
    aec = raw_env(**kwargs)
    aec = wrappers.ClipOutOfBoundsWrapper(aec)
    return wrappers.OrderEnforcingWrapper(aec)
