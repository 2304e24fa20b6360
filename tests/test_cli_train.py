"""The train, evaluate and predict commands, end to end on a tiny synthetic dataset."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from syndist import cli
from syndist.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
from tests.train_helpers import tiny_dataset, tiny_overrides, tiny_weights

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("command", ["train", "evaluate", "predict"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main([command, "--help"])
    assert done.value.code == 0
    assert "--checkpoint" in capsys.readouterr().out or command == "train"


@pytest.mark.train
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
    # the raw PNG is the network's own output: the image cropped as in training (FV's ego-vehicle crop),
    # resized to the run's 64×32, through the checkpoint's network, rounded to 1/256 m
    import torch

    from syndist.checkpoint import load_model
    from syndist.data import crop_box, image_tensor
    from syndist.woodscape import WOODSCAPE_CROPS

    model, config = load_model(checkpoint)
    image = cv2.imread(str(tiny_dataset() / "rgb_images" / "00000_FV.png"), cv2.IMREAD_COLOR)[..., ::-1]  # RGB
    left, top, width, height = crop_box(WOODSCAPE_CROPS["FV"], image.shape[1], image.shape[0])
    image = cv2.resize(np.ascontiguousarray(image[top:top + height, left:left + width]), (64, 32),
                       interpolation=cv2.INTER_AREA)
    with torch.no_grad():
        distance = model(image_tensor(image).unsqueeze(0))["distance"][0, 0].numpy()
    assert config.data.crop and (width, height) != (96, 72)  # the crop did cut something
    assert 0.5 < distance.min() and distance.max() < 255  # inside the range the encoding holds
    np.testing.assert_allclose(raw / 256.0, distance, atol=0.5 / 256 + 1e-5, rtol=0)  # round(metres × 256)
    assert distance.max() - distance.min() > 10 / 256  # a map, not a constant the encoding would hide errors in


@pytest.mark.train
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


# -- checkpoints that predict and evaluate cannot use ---------------------------------------------------------------
@pytest.fixture(scope="module")
def weights():
    return tiny_weights()


def _image(folder):
    """One 96×72 PNG to predict on: predict reads it before it would notice anything about the checkpoint."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "00000_FV.png"
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 256, (72, 96, 3), dtype=np.uint8))
    return path


def _both_commands_say(checkpoint, tmp_path, capsys, message):
    """``syndist predict`` and ``syndist evaluate`` on ``checkpoint`` exit 1 with ``message``, no traceback."""
    image = _image(tmp_path / "in")
    for argv in (["predict", "--checkpoint", str(checkpoint), "--input", str(image), "--out", str(tmp_path / "out")],
                 ["evaluate", "--checkpoint", str(checkpoint), "--data", str(tmp_path / "in")]):
        assert cli.main(argv) == 1, argv[0]
        captured = capsys.readouterr()
        assert captured.err.startswith(f"syndist {argv[0]}: {checkpoint}: "), captured.err
        assert message in captured.err, captured.err
        assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_weights_that_do_not_fit_the_configuration_are_named(weights, tmp_path, capsys):
    import torch

    from syndist.checkpoint import save_checkpoint

    config, weights = weights
    weights = dict(weights)
    del weights["network.encoder.conv1.weight"]  # missing
    weights["network.semantic_decoder.head.weight"] = torch.zeros(10, 16, 3, 3)  # unexpected: the run had no such head
    bias = next(k for k in weights if k.endswith("heads.0.bias"))
    weights[bias] = torch.zeros(2)  # another shape
    checkpoint = save_checkpoint(tmp_path / "mismatch.pt", {"config": config, "objective": weights})
    _both_commands_say(checkpoint, tmp_path, capsys,
                       f"{checkpoint}: the weights do not fit the checkpoint's configuration: "
                       "missing keys: encoder.conv1.weight; unexpected keys: semantic_decoder.head.weight; "
                       f"other shapes: {bias.removeprefix('network.')} 2 (expected 1)")


def test_a_checkpoint_of_another_format_version_is_named(weights, tmp_path, capsys):
    import torch


    config, weights = weights
    checkpoint = tmp_path / "future.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION + 1, "config": config,
                "objective": weights}, checkpoint)
    _both_commands_say(checkpoint, tmp_path, capsys,
                       f"{checkpoint}: checkpoint format version {CHECKPOINT_VERSION + 1}, this syndist reads "
                       f"version {CHECKPOINT_VERSION}")


def test_a_checkpoint_without_its_configuration_is_named(weights, tmp_path, capsys):
    from syndist.checkpoint import save_checkpoint

    _, weights = weights
    checkpoint = save_checkpoint(tmp_path / "no_config.pt", {"objective": weights, "step": 3})
    _both_commands_say(checkpoint, tmp_path, capsys,
                       f"{checkpoint}: no 'config' (the run's configuration); not a checkpoint written by syndist "
                       "train")
