"""Shared fixtures: a toy robot's data set and the policy trained on it (once a session)."""

import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import joyra  # noqa: E402
import toy  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
JOYRA_BIN = REPO / "target" / "release" / "joyra"


@pytest.fixture(scope="session")
def keys(tmp_path_factory):
    """An ed25519 key pair: (secret, public) paths."""
    return joyra.generate_keys(tmp_path_factory.mktemp("keys"))


@pytest.fixture(scope="session")
def toy_run(tmp_path_factory, keys):
    """20 toy episodes → train_local (tiny, 8 steps) → a signed policy export."""
    root = tmp_path_factory.mktemp("toy")
    toy.write_demos(root / "data", 20)
    spec = root / "job.toml"
    spec.write_text(toy.JOB.format(steps=200))
    seen = []
    status = joyra.train_local(spec, progress=lambda step, total: seen.append((step, total)))
    policy_dir = root / "policy"
    joyra.export_policy(status["last_checkpoint"], policy_dir, keys[0], noise_scale=0.0)
    return {"root": root, "status": status, "progress": seen, "policy": policy_dir}


def joyra_cli(*args):
    """Run the `joyra` binary (built by `cargo build --release`), or skip without it."""
    if not JOYRA_BIN.exists():
        pytest.skip(f"{JOYRA_BIN} not built")
    return subprocess.run([str(JOYRA_BIN), *map(str, args)], capture_output=True, text=True)
