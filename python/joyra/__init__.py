"""joyra from Python: robot demos as joyra episodes, training, signed policies, the sim G1.

The Rust extension (``joyra._joyra``) does the work; this package re-exports it and, when
gymnasium is installed, registers the simulated G1's tasks as ``joyra/SimG1-<task>-<setting>``.
"""

from ._joyra import (  # noqa: F401
    ACTION_DIM,
    Camera,
    Client,
    Embodiment,
    EpisodeWriter,
    JoyraError,
    Policy,
    SimG1,
    VerificationError,
    eval_noise_seed,
    evaluate,
    export_policy,
    generate_keys,
    index_data,
    slot_names,
    tasks,
    train_local,
)

__all__ = [
    "ACTION_DIM",
    "Camera",
    "Client",
    "Embodiment",
    "EpisodeWriter",
    "JoyraError",
    "Policy",
    "SimG1",
    "VerificationError",
    "eval_noise_seed",
    "evaluate",
    "export_policy",
    "generate_keys",
    "index_data",
    "slot_names",
    "tasks",
    "train_local",
]

try:  # gymnasium is optional
    from . import _gym

    _gym.register_all()
except ImportError:  # pragma: no cover - exercised where gymnasium is absent
    pass
