"""Observation wrappers for gymnax-style environments.

:class:`KalmanFilterObservation` runs the paper's Kalman filter (``jaxflow.filters``) on
every observation and, where the environment defines ``reward_from_obs``, recomputes the
reward from the filtered observation, as the published code does in cases I and III
(Fan et al. 2020 §3.1). ``KalmanParams.enabled = 0`` turns it into a pass-through
(case II) that can share a vmap with filtered runs.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from jaxflow import filters


class FilteredParams(NamedTuple):
    env: Any
    kf: filters.KalmanParams = filters.KalmanParams()


class FilteredState(NamedTuple):
    env: Any
    kf: filters.KalmanState


class KalmanFilterObservation:
    """Wrap ``env`` so that its observations pass through a Kalman filter."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):  # spaces, task, name, ... come from the inner env
        return getattr(self.env, name)

    @property
    def default_params(self) -> FilteredParams:
        return FilteredParams(env=self.env.default_params)

    def reset(self, key, params: FilteredParams | None = None):
        params = self.default_params if params is None else params
        obs, state = self.env.reset(key, params.env)
        kf = filters.init(params.kf, obs.shape[-1], obs.dtype, first=obs)
        kf, out = filters.update(kf, obs, params.kf)
        return out, FilteredState(state, kf)

    def step(
        self, key, state: FilteredState, action, params: FilteredParams | None = None
    ):
        params = self.default_params if params is None else params
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key, state.env, action, params.env
        )
        kf, out = filters.update(state.kf, obs, params.kf)
        if hasattr(self.env, "reward_from_obs"):
            filtered = self.env.reward_from_obs(out, info["eps"], params.env)
            # a failed step (solver blow-up, or a tank fault) earns nothing
            failed = info["failed"]
            reward = jnp.where(failed, 0.0, filtered)
        info = dict(info, raw_obs=obs)
        return out, FilteredState(env_state, kf), reward, terminated, truncated, info
