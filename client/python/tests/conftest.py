"""A real `lesv serve` on loopback for the tests, over the synthetic demo room.

The room's features live in the tiny text tower's embedding space, so text queries and
text labels work. Needs the `lesv` binary (`LESV_BIN`, else the checkout's
target/release/lesv: `cargo build --release`) and the tiny tower `scripts/setup-tools`
makes; without them the tests fail saying so rather than skip.
"""

import json
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
LESV = Path(os.environ.get("LESV_BIN", ROOT / "target" / "release" / "lesv"))
TOWER = ROOT / ".tools" / "models" / "tiny-text"
RUNTIME = ROOT / ".tools" / "lib" / "libonnxruntime.so"
TOKEN = "python-client-test-token"


def lesv(*args: str) -> str:
    out = subprocess.run([str(LESV), *args], capture_output=True, text=True, env=_env())
    if out.returncode != 0:
        raise AssertionError(f"lesv {' '.join(args)} failed:\n{out.stderr}")
    return out.stdout


def _env():
    env = dict(os.environ, RUST_LOG="warn")
    return env


def tower_flags():
    return ["--text-model", str(TOWER), "--onnxruntime", str(RUNTIME)]


class Server:
    """`lesv serve ARGS` on an ephemeral port, stopped by `stop()`."""

    def __init__(self, data: Path, *extra: str):
        self.process = subprocess.Popen(
            [str(LESV), "serve", "--data", str(data), "--addr", "127.0.0.1:0", "--rescan-secs", "1", *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=_env(),
        )
        for line in self.process.stdout:
            if line.startswith("lesv: listening on "):
                self.addr = line.split()[-1]
                break
        else:
            raise AssertionError("lesv serve exited before listening")
        # Keep reading so the server never blocks on a full stdout pipe.
        threading.Thread(target=self.process.stdout.read, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://{self.addr}"

    def stop(self):
        self.process.kill()
        self.process.wait()


class Room:
    """The fused demo room: where its files are, its classes and ground truth."""

    def __init__(self, root: Path):
        missing = [str(p) for p in (LESV, TOWER / "text_tower.json", RUNTIME) if not p.exists()]
        if missing:
            raise AssertionError(
                "missing " + ", ".join(missing) + ": run `cargo build --release` and scripts/setup-tools"
            )
        self.root = root
        self.scene = root / "scene"
        self.data = root / "data"
        lesv("demo-scene", "--out", str(self.scene), "--seed", "0", *tower_flags())
        lesv("fuse", str(self.scene), "--data", str(self.data), "--scene-id", "demo")
        gt = self.scene / "gt"
        self.points = np.load(gt / "points.npy")
        self.truth = np.load(gt / "labels.npy")
        self.classes = json.loads((gt / "classes.json").read_text())["classes"]


@pytest.fixture(scope="session")
def room():
    root = Path(tempfile.mkdtemp(prefix="lesv-py-"))
    try:
        yield Room(root)
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def server(room):
    server = Server(room.data, *tower_flags())
    yield server
    server.stop()


@pytest.fixture()
def client(server):
    import lesv

    with lesv.Client(server.addr, timeout=60) as client:
        yield client
