"""The train, evaluate and predict commands, end to end on a tiny synthetic dataset."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from syndist import cli
from tests.train_helpers import tiny_dataset, tiny_overrides

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("command", ["train", "evaluate", "predict"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main([command, "--help"])
    assert done.value.code == 0
    assert "--checkpoint" in capsys.readouterr().out or command == "train"


def test_train_evaluate_predict(tmp_path, capsys):
    run = tmp_path / "run"
    overrides = [o for o in tiny_overrides(run, "schedule.max_steps=2") if not o.startswith("run.out=")]
    assert cli.main(["train", "--set", *overrides, "--out", str(run)]) == 0
    checkpoint = run / "checkpoints" / "step_0000002.pt"
    assert checkpoint.is_file() and (run / "config.yaml").is_file() and (run / "log.jsonl").is_file()
    metrics = tmp_path / "metrics.json"
    assert cli.main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(tiny_dataset()), "--split", "test",
                     "--baselines", "train", "--out", str(metrics)]) == 0
    table = json.loads(metrics.read_text())
    assert set(table) == {"model", "constant", "row_median"}
    assert table["model"]["images"] == table["constant"]["images"] == 8
    assert "row_median" in capsys.readouterr().out
    # a `syndist import` folder without a speed: median scaling unless told otherwise
    unscaled = tmp_path / "unscaled"
    shutil.copytree(tiny_dataset(), unscaled)
    (unscaled / "import.json").write_text(json.dumps({"metric_scale": False}), encoding="utf-8")
    tables = {}
    for name, data, flags in (("auto", unscaled, []), ("explicit", tiny_dataset(), ["--median-scaling"]),
                              ("off", unscaled, ["--no-median-scaling"])):
        assert cli.main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--split", "test",
                         *flags, "--out", str(tmp_path / f"{name}.json")]) == 0
        tables[name] = json.loads((tmp_path / f"{name}.json").read_text())["model"]
        said = capsys.readouterr().out
        assert ("import.json says the recording has no metric scale" in said) == (name == "auto")
    assert tables["auto"] == pytest.approx(tables["explicit"], rel=1e-9)
    assert tables["off"] == pytest.approx(table["model"], rel=1e-9)
    assert tables["auto"]["abs_rel"] != pytest.approx(tables["off"]["abs_rel"], rel=1e-3)
    out = tmp_path / "predictions"
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--input", str(tiny_dataset() / "rgb_images"),
                     "--out", str(out)]) == 0
    raw = cv2.imread(str(out / "00000_FV_distance_raw.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (32, 64) and raw.min() > 0  # metres × 256, 0.1 m at least
    colour = cv2.imread(str(out / "00000_FV_distance.png"))
    assert colour.shape == (32, 64, 3)


def test_resume_auto_continues(tmp_path):
    run = tmp_path / "run"
    overrides = [o for o in tiny_overrides(run, "schedule.max_steps=1") if not o.startswith("run.out=")]
    assert cli.main(["train", "--set", *overrides, "--out", str(run)]) == 0
    more = [o.replace("max_steps=1", "max_steps=2") for o in overrides]
    assert cli.main(["train", "--set", *more, "--out", str(run), "--resume", "auto"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()
             if "loss" in json.loads(line)]
    assert steps == [1, 2]


def test_bad_input_is_a_clear_message(tmp_path, capsys):
    assert cli.main(["train", "--set", "optim.lrr=1"]) == 2
    assert "optim.lrr: unknown key" in capsys.readouterr().err
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    assert cli.main(["evaluate", "--checkpoint", str(broken), "--data", str(tiny_dataset())]) == 1
    assert "not a readable checkpoint" in capsys.readouterr().err
    assert cli.main(["predict", "--checkpoint", str(broken), "--input", str(tmp_path / "none.png"),
                     "--out", str(tmp_path)]) == 1
    assert "no such image" in capsys.readouterr().err
