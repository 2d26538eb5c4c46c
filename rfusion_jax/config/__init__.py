"""Typed, frozen, hashable configuration loaded from YAML with dotted overrides.

Every field has a default, a one-line doc and, where it matters, a valid range (`schema`).
Configs are passed to jitted code as static arguments, so every section is a frozen dataclass
of scalars, strings and tuples (hashable by construction). Files and overrides are read by
`loading`.

    cfg = load_config("configs/default.yaml", overrides=["train.num_envs=4096"])

An unknown key, a wrong type or an out-of-range value raises `ConfigError` naming the dotted
key, the bad value and the file or override that set it.
"""

from rfusion_jax.config.fields import ConfigError
from rfusion_jax.config.loading import (
    config_from_dict,
    config_hash,
    config_value,
    describe,
    load_config,
    read_config_file,
    to_dict,
    with_sections,
)
from rfusion_jax.config.schema import (
    CameraConfig,
    ChannelConfig,
    Config,
    EnvConfig,
    FeaturesConfig,
    FusionConfig,
    GraspConfig,
    GraspTrainConfig,
    HardwareConfig,
    LocalizeConfig,
    RetrievalConfig,
    RewardConfig,
    RFConfig,
    ScenesConfig,
    TrainConfig,
    WorkspaceConfig,
    WristConfig,
)

__all__ = [
    "CameraConfig", "ChannelConfig", "Config", "ConfigError", "EnvConfig", "FeaturesConfig",
    "FusionConfig",
    "GraspConfig", "GraspTrainConfig", "HardwareConfig", "LocalizeConfig", "RFConfig",
    "RetrievalConfig", "RewardConfig", "ScenesConfig", "TrainConfig",
    "WorkspaceConfig", "WristConfig", "config_from_dict", "config_hash", "config_value", "describe",
    "load_config", "read_config_file", "to_dict", "with_sections",
]
