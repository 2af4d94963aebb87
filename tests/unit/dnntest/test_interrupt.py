"""``wamival dnntest`` streams its tests to disk and leaves a readable partial result on SIGTERM or
Ctrl-C (issue 14)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from wamival.dnntest.driver import GeneratedTest, KeptTests, _interruptible

MODEL = """
import torch
from torch import nn

def build():
    torch.manual_seed(0)
    # 1000 hidden neurons: neuron coverage has conditions enough to run until it is stopped
    return nn.Sequential(nn.Flatten(), nn.Linear(2 * 8 * 8, 1000), nn.ReLU(), nn.Linear(1000, 2)).eval()
"""


@pytest.mark.slow
def test_sigterm_stops_a_run_that_writes_its_tests_so_far(tmp_path: Path) -> None:
    (tmp_path / "interrupt_model.py").write_text(textwrap.dedent(MODEL))
    inputs = tmp_path / "x.npy"
    np.save(inputs, np.random.default_rng(0).uniform(0, 1, (4, 2, 8, 8)).astype(np.float32))
    out = tmp_path / "out"
    spool = tmp_path / ".out.tests.part"
    src = str(Path(__file__).resolve().parents[3] / "src")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), src, os.environ.get("PYTHONPATH", "")]))
    argv = [sys.executable, "-m", "wamival", "dnntest", "--model", "interrupt_model:build", "--inputs",
            str(inputs), "--criterion", "nc", "--engine", "gradient", "--epsilon", "0.3", "--budget",
            "1000000", "--out", str(out)]
    proc = subprocess.Popen(argv, env=env, cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        if spool.exists() and spool.stat().st_size >= 2 * 2 * 8 * 8 * 4:  # two tests on disk already
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted after" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and 2 <= summary["tests"] < 1_000_000
    with np.load(out / "tests.npz", allow_pickle=False) as z:
        assert z["inputs"].shape == (summary["tests"], 2, 8, 8)
        assert len(z["condition"]) == summary["tests"]
    assert not spool.exists()


def test_spooled_tests_equal_the_in_memory_ones(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    tests = [GeneratedTest(rng.uniform(0, 1, (2, 3, 3)).astype(np.float32), i, 0.1 * i, f"c{i}", i % 2 == 0)
             for i in range(5)]
    memory, spooled = KeptTests((2, 3, 3)), KeptTests((2, 3, 3), tmp_path / "spool.part")
    for t in tests:
        memory.append(t)
        spooled.append(t)
    assert (tmp_path / "spool.part").stat().st_size == 5 * 2 * 3 * 3 * 4  # on disk as they come
    a, b = memory.arrays(), spooled.arrays()
    assert set(a) == set(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    assert spooled.n_adversarial == 3
    assert torch.from_numpy(b["inputs"]).shape == (5, 2, 3, 3)  # writable (copy-on-write): no warning


def test_ctrl_c_requests_a_stop_and_a_second_one_stops_at_once() -> None:
    with _interruptible() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
