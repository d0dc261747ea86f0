"""The batched formation environment (SPEC sections 1-6)."""

from formation.env.config import ConfigError, EnvConfig, build_env_config, config_number
from formation.env.spawn import SpawnError
from formation.env.world import (
           CAUSES,
           ENTITY_AGENT,
           ENTITY_DYNAMIC,
           ENTITY_PAD,
           ENTITY_STATIC,
           ENTITY_WALL,
           FormationEnv,
)

__all__ = ["CAUSES", "ConfigError", "ENTITY_AGENT", "ENTITY_DYNAMIC", "ENTITY_PAD", "ENTITY_STATIC",
           "ENTITY_WALL", "EnvConfig", "FormationEnv", "SpawnError", "build_env_config", "config_number"]
