"""A training process killed with SIGKILL mid-checkpoint, then resumed: its half-written temporary
checkpoint is removed and the steps it logged after its last checkpoint are logged once (appendix F)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from syndist.checkpoint import remove_stale_checkpoints, truncate_log
from syndist.config import load_config
from syndist.train import Trainer
from tests.train_helpers import tiny_overrides

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")

CHILD = textwrap.dedent('''
    import sys
    from pathlib import Path
    import torch
    from syndist.config import load_config
    from syndist.train import train

    out, marker = Path(sys.argv[1]), Path(sys.argv[2])
    overrides = sys.argv[3:]
    original = torch.save
    saves = []

    def stalled_save(obj, file, *args, **kwargs):
        saves.append(1)
        if len(saves) < 2:
            return original(obj, file, *args, **kwargs)
        file.write(b"half a checkpoint")  # the second checkpoint stops mid-write, as a kill would find it
        file.flush()
        marker.write_text("writing")
        import time
        time.sleep(600)

    torch.save = stalled_save
    train(load_config(None, overrides))
''')


def _overrides(out: Path) -> list[str]:
    return tiny_overrides(out, "schedule.max_steps=6", "run.checkpoint_every=2", "run.log_every=1",
                          "run.eval_every=100000")


@pytest.mark.train
def test_sigkill_mid_checkpoint_then_resume_leaves_nothing_behind_and_logs_each_step_once(tmp_path):
    out, marker = tmp_path / "run", tmp_path / "writing"
    script = tmp_path / "child.py"
    script.write_text(CHILD, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, str(script), str(out), str(marker), *_overrides(out)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while not marker.exists():
            assert child.poll() is None, "the child ended before its second checkpoint"
            assert time.monotonic() < deadline, "the child never reached its second checkpoint"
            time.sleep(0.1)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    stale = list((out / "checkpoints").glob(".step_*.pt.*.tmp"))
    assert [p.name.split(".")[1] for p in stale] == ["step_0000004"]  # the kill left the half-written file
    logged = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4]

    trainer = Trainer(load_config(None, _overrides(out)))
    trainer.resume("auto")
    assert trainer.step == 2
    trainer.fit()
    assert not list((out / "checkpoints").glob("*.tmp"))
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()
             if "loss" in json.loads(line)]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_truncate_log_keeps_the_records_up_to_the_step_and_drops_a_torn_line(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"step": 1}\n{"step": 2, "eval": {}}\n{"step": 3}\n{"step": 4', encoding="utf-8")
    assert truncate_log(path, 2) == 2
    assert path.read_text() == '{"step": 1}\n{"step": 2, "eval": {}}\n'
    assert truncate_log(path, 2) == 0
    assert truncate_log(tmp_path / "missing.jsonl", 3) == 0


def test_remove_stale_checkpoints_keeps_the_finished_ones(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    (folder / "step_0000002.pt").write_bytes(b"done")
    (folder / ".step_0000004.pt.123.tmp").write_bytes(b"half")
    assert [p.name for p in remove_stale_checkpoints(tmp_path)] == [".step_0000004.pt.123.tmp"]
    assert sorted(p.name for p in folder.iterdir()) == ["step_0000002.pt"]
