"""``vmbrl3 train``'s settings as one dataclass, as
:class:`~vmbrl3_sb3.pretraining.pretrain_config.PretrainConfig` is ``vmbrl3 pretrain``'s: the flags' defaults are
written here once (the CLI's help reads them), and a run's
``config.yml`` keeps them as its ``settings``. The agent's own hyperparameters are not here: ``VMBRL3``'s signature
holds their defaults, the zoo what differs per env, and ``hyperparams`` the ``-p key=value`` overrides.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Settings a resumed run may change (``log_dir``: the run folder may have moved); the others must match config.yml.
RESUMABLE_CHANGES = ("steps", "device", "log_dir", "tensorboard_log")
_INTS = ("steps", "seed", "n_envs", "eval_freq", "eval_episodes", "n_eval_envs", "checkpoint_freq")
#: What a run whose config.yml predates a setting did: it resumes doing the same.
_BEFORE_THE_SETTING = {"n_eval_envs": 1}


@dataclass
class TrainConfig:
    """The settings of one ``vmbrl3 train`` run (a flag each, ``--n-envs`` for ``n_envs``).

    ``n_eval_envs``: evaluation envs stepped together (at most ``eval_episodes``; rl-zoo's ``--n-eval-envs``),
    the episodes split among them as SB3's ``evaluate_policy`` does. The policy then acts for all of them in one
    batch (faster: the README's Benchmarks); each env is seeded on its own
    (:class:`~vmbrl3_sb3.app.training.RunEvalCallback`), so which episodes are drawn depends on the count.
    """

    env: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    pretrained: str | None = None
    variant: str | None = None
    size: str | None = None
    encoder: str | None = None
    steps: int = 250_000
    seed: int = 0
    n_envs: int = 1
    log_dir: str = "runs"
    eval_freq: int = 10_000
    eval_episodes: int = 5
    n_eval_envs: int = 5
    checkpoint_freq: int = 25_000
    device: str = "auto"
    tensorboard_log: str | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)
    run_name: str | None = None

    def __post_init__(self) -> None:
        for key in _INTS:
            setattr(self, key, int(getattr(self, key)))

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The settings' names (the flags' destinations)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> TrainConfig:
        """The settings of a new run from the flags given; a ValueError names a bad one."""
        config = cls(**options)
        if not config.env:
            raise ValueError("vmbrl3 train needs --env ID (or --resume RUN_DIR)")
        if config.steps < 1:
            raise ValueError(f"--steps must be a positive number, got {config.steps}; pass e.g. --steps 100000")
        if config.eval_episodes < 1:
            raise ValueError(f"--eval-episodes must be positive, got {config.eval_episodes}; pass e.g. "
                             "--eval-episodes 5")
        if config.n_eval_envs < 1:
            raise ValueError(f"--n-eval-envs must be positive, got {config.n_eval_envs}; pass e.g. --n-eval-envs 5")
        for key in ("eval_freq", "checkpoint_freq"):
            if getattr(config, key) < 0:
                raise ValueError(f"--{key.replace('_', '-')} must be 0 (off) or positive, got {getattr(config, key)}")
        if config.run_name is not None and (not config.run_name.strip(".") or Path(config.run_name).name
                                            != config.run_name):
            raise ValueError(f"--run-name {config.run_name!r}: a folder name, without '/' (e.g. --run-name "
                             "cheetah_fixed_s0)")
        return config

    @classmethod
    def resumed(cls, stored: Mapping[str, Any], options: Mapping[str, Any], run_dir: str | Path) -> TrainConfig:
        """A run's ``stored`` settings with the changes of ``options`` a resume allows (:data:`RESUMABLE_CHANGES`);
        a ValueError for any other difference. Settings added since the run started take what the run did before
        they existed (``n_eval_envs`` 1), else their defaults."""
        settings = {**dataclasses.asdict(cls()), **_BEFORE_THE_SETTING,
                    **{k: v for k, v in stored.items() if k in cls.keys()}}
        for key, value in options.items():
            if key not in RESUMABLE_CHANGES and key in settings and settings[key] != value:
                flag = "-p" if key == "hyperparams" else f"--{key.replace('_', '-')}"
                raise ValueError(f"--resume {run_dir}: the run was started with {flag} {settings[key]!r}, not "
                                 f"{value!r}; drop the flag or start another run")
        settings.update({k: options[k] for k in RESUMABLE_CHANGES if k in options})
        return cls(**settings)

    def as_dict(self) -> dict[str, Any]:
        """The settings as ``config.yml`` keeps them."""
        return dataclasses.asdict(self)


__all__ = ["RESUMABLE_CHANGES", "TrainConfig"]
