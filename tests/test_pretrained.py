"""ImageNet initialisation (model.pretrained): it initialises the run, and the run's checkpoints never need the
file again: predict, evaluate, the ONNX export's loader and a resumed run work once it is gone."""

from __future__ import annotations

import pytest
import torch

from syndist import cli, onnx_export, train
from syndist.checkpoint import load_model
from syndist.config import load_config
from syndist.models.resnet import ResNet
from tests.train_helpers import tiny_dataset, tiny_overrides

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture()
def imagenet_file(tmp_path):
    """A torchvision-shaped ResNet-18 state dict (seeded, not ImageNet's numbers) in a file."""
    torch.manual_seed(3)
    state = ResNet(18).state_dict()
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(state, path)
    return path, state


@pytest.mark.train
def test_pretrained_initialises_and_is_never_read_again(imagenet_file, tmp_path, capsys):
    path, state = imagenet_file
    run = tmp_path / "run"
    overrides = tiny_overrides(run, "schedule.max_steps=1", f"model.pretrained={path}")
    trainer = train.Trainer(load_config(None, overrides))
    encoder, pose = trainer.objective.network.encoder, trainer.objective.pose.encoder
    assert torch.equal(encoder.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    assert torch.equal(encoder.bn1.running_var, state["bn1.running_var"])
    w = state["conv1.weight"]  # the pose network's stem takes two frames: the kernel twice, halved
    assert torch.equal(pose.conv1.weight, torch.cat([w, w], dim=1) / 2)
    assert torch.equal(pose.layer4[0].conv1.weight, state["layer4.0.conv1.weight"])
    del trainer
    assert cli.main(["train", "--set", *overrides]) == 0
    checkpoint = run / "checkpoints" / "step_0000001.pt"
    path.unlink()  # another machine: the ImageNet file is not there
    model, config = load_model(checkpoint)
    assert config.model.pretrained == str(path)  # the record of what the run started from
    saved = torch.load(checkpoint, weights_only=True)["objective"]
    assert all(torch.equal(v, saved[f"network.{k}"]) for k, v in model.state_dict().items())
    assert onnx_export.load_network(checkpoint)[1] == config  # what `syndist export-onnx` loads
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--input", str(tiny_dataset() / "rgb_images"),
                     "--out", str(tmp_path / "predictions")]) == 0
    assert cli.main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(tiny_dataset()), "--split", "test",
                     "--out", str(tmp_path / "metrics.json")]) == 0
    resumed = [o for o in overrides if not o.startswith("schedule.max_steps")] + ["schedule.max_steps=2"]
    assert cli.main(["train", "--set", *resumed, "--resume", "auto"]) == 0  # its weights come from the checkpoint
    assert (run / "checkpoints" / "step_0000002.pt").is_file()
    assert "Traceback" not in capsys.readouterr().err


def test_a_pretrained_file_that_is_not_a_state_dict_is_named(tmp_path):
    from syndist.models.resnet import ResNetEncoder

    text = tmp_path / "resnet18.pth"
    text.write_text("not weights", encoding="utf-8")
    with pytest.raises(ValueError, match=f"^pretrained: {text}: not a state_dict written by torch.save "
                                         r"\(UnpicklingError\)$"):
        ResNetEncoder(18, pretrained=text)
    with pytest.raises(FileNotFoundError, match=f"^pretrained: {tmp_path / 'none.pth'}: no such file; it names "
                                                "torchvision's ImageNet weights, which syndist never downloads: "
                                                "fetch resnet18-f37072fd.pth, resnet50-0676ba61.pth"):
        ResNetEncoder(18, pretrained=tmp_path / "none.pth")
