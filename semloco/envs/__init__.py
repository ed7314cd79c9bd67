"""Batched MuJoCo Go2 environments (TorchRL ``EnvBase``) and their obstacle layouts."""

from __future__ import annotations

__all__ = ["Go2Env", "EnvConfig", "DomainRandomization"]


def __getattr__(name):  # lazy: importing the catalogue should not build MuJoCo models
    if name in __all__:
        from semloco.envs import go2_env

        return getattr(go2_env, name)
    raise AttributeError(name)
