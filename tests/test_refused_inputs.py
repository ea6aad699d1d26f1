"""Bad input that used to end in a traceback: each is now exit code 2 and one line saying what is wrong."""

from __future__ import annotations

import hashlib
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from dmca.agent.onnx_policy import MODELS_DIR

pytestmark = [pytest.mark.timeout(180)]

NO_TORCH = "import sys; sys.modules['torch'] = None; from dmca.deploy.cli import main; sys.exit(main(sys.argv[1:]))"


def corrupt_model(tmp: Path) -> Path:
    """A copy of the shipped dmca whose policy graph is garbage, with its card's sha256 made to match."""
    d = tmp / "broken"
    d.mkdir()
    card = json.loads((MODELS_DIR / "dmca.json").read_text())
    for g in card["graphs"].values():
        shutil.copy(MODELS_DIR / g["file"], d / g["file"])
    bad = d / card["graphs"]["policy"]["file"]
    bad.write_bytes(b"this is not an onnx file" * 100)
    card["graphs"]["policy"]["sha256"] = hashlib.sha256(bad.read_bytes()).hexdigest()
    card["graphs"]["policy"]["bytes"] = bad.stat().st_size
    (d / "dmca.json").write_text(json.dumps(card))
    return d / "dmca.json"


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("train-without-torch", "dmca train needs torch, which comes with the train extra"),
        ("export-without-torch", "dmca export needs torch, which comes with the train extra"),
        ("onnx-that-does-not-parse", "is not a graph onnxruntime can load"),
        ("profile-with-a-syntax-error", "bad zenoh config file"),
        ("agent-port-in-use", "the port is in use by another process"),
        ("world-port-in-use", "the port is in use by another process"),
    ],
)
def test_refused_in_one_line(tmp_path: Path, case: str, message: str) -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    ep = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
    if case == "agent-port-in-use":
        argv = [sys.executable, "-m", "dmca.deploy.cli", "agent", "--id", "0", "--fleet", "refused-port",
                "--listen", ep]
    elif case == "world-port-in-use":
        argv = [sys.executable, "-m", "dmca.deploy.cli", "world", "--scenario", "circle", "--agents", "2", "--out",
                str(tmp_path / "w"), "--fleet", "refused-port", "--listen", ep]
    elif case == "train-without-torch":
        argv = [sys.executable, "-c", NO_TORCH, "train"]
    elif case == "export-without-torch":
        argv = [sys.executable, "-c", NO_TORCH, "export", "--untrained", "--out", str(tmp_path), "--name", "x"]
    elif case == "profile-with-a-syntax-error":
        (tmp_path / "bad.json5").write_text('{ mode: "peer", listen: { endpoints: [ "tcp/127.0.0.1:0" ] ')
        argv = [sys.executable, "-m", "dmca.deploy.cli", "agent", "--id", "0", "--profile", str(tmp_path / "bad.json5")]
    else:
        argv = [sys.executable, "-m", "dmca.deploy.cli", "eval", "--scenario", "circle", "--agents", "2",
                "--trials", "1", "--policies", str(corrupt_model(tmp_path)), "--out", str(tmp_path / "out")]
    with taken:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=150)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
