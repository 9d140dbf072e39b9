"""Type stubs of the joyra package (the Rust extension joyra._joyra, re-exported)."""

from os import PathLike
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

_Path = Union[str, PathLike]
_Dim = Union[str, Tuple[str, str], Tuple[str, str, str]]
_Images = Union[Mapping[str, npt.NDArray[np.uint8]], Sequence[npt.NDArray[np.uint8]], npt.NDArray[np.uint8]]

ACTION_DIM: int

class JoyraError(Exception):
    """An error of joyra's Rust code; the message names what and where."""

class VerificationError(JoyraError):
    """A policy export that did not verify: unsigned, tampered, wrong key, missing part."""

class Camera:
    """A pinhole camera of a declared embodiment."""
    def __init__(self, name: str, width: int, height: int, fov_deg: float = 60.0,
                 translation: Tuple[float, float, float] = (0.0, 0.0, 0.0),
                 rotation_xyzw: Tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> None: ...
    @property
    def name(self) -> str: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...

class Embodiment:
    """A robot: its action and state values (each on a unified slot), cameras, control rate."""
    def __init__(self, name: str, action: Sequence[_Dim], state: Optional[Sequence[_Dim]] = None,
                 cameras: Sequence[Camera] = (), control_hz: float = 20.0) -> None: ...
    @staticmethod
    def named(name: str) -> "Embodiment":
        """A built-in embodiment (g1_gripper, g1_dexterous, single_arm_gripper, human_hand)."""
    @property
    def name(self) -> str: ...
    @property
    def key(self) -> str: ...
    @property
    def declared(self) -> bool: ...
    @property
    def action_names(self) -> List[str]: ...
    @property
    def action_units(self) -> List[str]: ...
    @property
    def action_slots(self) -> List[str]: ...
    @property
    def state_names(self) -> List[str]: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def state_dim(self) -> int: ...
    @property
    def cameras(self) -> List[Camera]: ...
    @property
    def control_hz(self) -> float: ...

class EpisodeWriter:
    """One episode of any embodiment into an MCAP file of joyra's schema."""
    def __init__(self, path: _Path, embodiment: Embodiment, instruction: str, task: str = "custom",
                 source: str = "real", episode_id: Optional[str] = None, seed: int = 0,
                 setting: str = "easy") -> None: ...
    def add_frame(self, images: Mapping[str, npt.NDArray[np.uint8]], state: npt.ArrayLike,
                  action: npt.ArrayLike, subtask: Optional[str] = None) -> None:
        """Append one control tick; ValueError names the field and frame of bad input."""
    def close(self) -> None:
        """Write the episode and finish the file."""
    @property
    def frames(self) -> int: ...
    @property
    def path(self) -> str: ...
    def __enter__(self) -> "EpisodeWriter": ...
    def __exit__(self, exc_type: Any = None, exc: Any = None, tb: Any = None) -> bool: ...

class Policy:
    """A verified policy export."""
    @staticmethod
    def load(dir: _Path, key: _Path, embodiment: Union[Embodiment, str, None] = None) -> "Policy":
        """Load and verify (digests, ed25519 signature, parts) as the robot runtime does."""
    def reset(self, noise_seed: int = 0) -> None:
        """Start a new episode."""
    def act(self, images: _Images, state: npt.ArrayLike, instruction: str,
            noise_seed: Optional[int] = None) -> npt.NDArray[np.float32]:
        """An (horizon, action_dim) chunk in the embodiment's units; releases the GIL."""
    def executed(self, state: npt.ArrayLike, action: npt.ArrayLike) -> None:
        """Report an executed action (the episode's states and gripper toggles)."""
    def time_rust_act(self, images: _Images, state: npt.ArrayLike, instruction: str, n: int = 20) -> float:
        """Mean µs of n Rust Policy::act calls on this observation."""
    @property
    def embodiment(self) -> Embodiment: ...
    @property
    def embodiments(self) -> List[str]: ...
    @property
    def horizon(self) -> int: ...
    @property
    def n_cameras(self) -> int: ...
    @property
    def cameras(self) -> List[Camera]: ...
    @property
    def image_size(self) -> int: ...
    @property
    def n_action_steps(self) -> int: ...
    @property
    def digest(self) -> str: ...
    @property
    def last_subtask(self) -> str: ...

class SimG1:
    """The simulated G1, gymnasium-style."""
    def __init__(self, task: str = "cup", setting: str = "easy", image_size: int = 64,
                 wrist_cameras: bool = False, embodiment: str = "g1_gripper",
                 max_ticks: Optional[int] = None) -> None: ...
    @staticmethod
    def for_policy(policy: Policy, task: str = "cup", setting: str = "easy",
                   max_ticks: Optional[int] = None) -> "SimG1": ...
    def reset(self, seed: Optional[int] = None, options: Any = None) -> Tuple[Dict[str, Any], Dict[str, Any]]: ...
    def step(self, action: npt.ArrayLike) -> Tuple[Dict[str, Any], float, bool, bool, Dict[str, Any]]: ...
    def render(self) -> npt.NDArray[np.uint8]: ...
    @property
    def embodiment(self) -> Embodiment: ...
    @property
    def task(self) -> str: ...
    @property
    def max_ticks(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def control_hz(self) -> float: ...

class Client:
    """A coordinator client (joyra job submit|status|cancel|logs)."""
    def __init__(self, connect: str = "tcp/127.0.0.1:7447", namespace: str = "joyra",
                 user: Optional[str] = None, zenoh_config: Optional[_Path] = None,
                 timeout_s: float = 10.0) -> None: ...
    def submit(self, spec_path: _Path) -> str: ...
    def status(self, job: Optional[str] = None) -> List[Dict[str, Any]]: ...
    def cancel(self, job: str) -> str: ...
    def logs(self, job: str, follow: bool = False) -> List[Tuple[int, str]]: ...

def slot_names() -> List[str]:
    """The unified layout's dimension names, index by index."""
def tasks() -> List[str]:
    """The sim's task names."""
def generate_keys(dir: _Path) -> Tuple[str, str]:
    """An ed25519 key pair in dir: (secret, public) paths."""
def export_policy(checkpoint: _Path, out: _Path, signing_key: _Path,
                  embodiments: Optional[Sequence[str]] = None, n_action_steps: Optional[int] = None,
                  noise_scale: Optional[float] = None) -> str:
    """A checkpoint as a signed policy export; returns its digest."""
def evaluate(policy_dir: _Path, key: _Path, tasks: Sequence[str] = ("cup",), setting: str = "easy",
             trials: int = 1, seed: int = 0, max_ticks: Optional[int] = None, jobs: int = 1) -> Dict[str, Any]:
    """joyra policy eval in-process; its results.json as a dict."""
def eval_noise_seed(task: str, eval_seed: int, trial_seed: int) -> int:
    """The base noise seed joyra policy eval gives a trial."""
def index_data(dir: _Path) -> Dict[str, Any]:
    """Index a data directory as joyra data index does."""
def train_local(spec_path: _Path, progress: Union[bool, Callable[[int, int], Any], None] = None,
                state_dir: Optional[_Path] = None) -> Dict[str, Any]:
    """joyra train --local in-process; returns the final status."""
