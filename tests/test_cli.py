"""The command line: every command answers --help, and configuration dataclasses become options."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Literal

import pytest

from syndist import cli


@pytest.mark.parametrize("command", ["export", "generate", "train", "evaluate", "predict", "benchmark", "ablate"])
def test_every_command_has_help(command, capsys):
    """In this process (`python -m syndist.cli` itself is run by the next test): a second interpreter
    importing torch costs two seconds a command."""
    with pytest.raises(SystemExit) as exited:
        cli.main([command, "--help"])
    assert exited.value.code == 0, capsys.readouterr().err
    assert capsys.readouterr().out.startswith(f"usage: syndist {command}")


def test_top_level_help_lists_the_commands():
    result = subprocess.run([sys.executable, "-m", "syndist.cli", "--help"], capture_output=True, text=True)
    for command in ("export", "generate", "train", "evaluate", "predict", "benchmark", "ablate"):
        assert command in result.stdout


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    out: Path = dataclasses.field(metadata={"help": "where to write"})
    layout: Literal["woodscape", "kitti"] = "woodscape"
    frames: int = 3
    scale: float = 0.5
    use_ssim: bool = True
    size: tuple[int, ...] = (64, 32)


def test_dataclass_options_round_trip(tmp_path):
    parser = cli.argparse.ArgumentParser()
    cli.add_dataclass_arguments(parser, ToyConfig)
    args = parser.parse_args(["--out", str(tmp_path), "--layout", "kitti", "--frames", "7", "--no-use-ssim",
                              "--size", "128", "96"])
    config = cli.dataclass_from_args(ToyConfig, args)
    assert config == ToyConfig(out=tmp_path, layout="kitti", frames=7, scale=0.5, use_ssim=False, size=(128, 96))
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "x", "--layout", "cityscapes"])  # not a choice
    with pytest.raises(SystemExit):
        parser.parse_args([])  # --out is required: the field has no default
    assert "where to write" in parser.format_help()


def _generate(out: Path, *options: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "syndist.cli", "generate", "--out", str(out), *options],
                          capture_output=True, text=True)


def test_generate_writes_a_woodscape_dataset_that_the_reader_loads(tmp_path):
    """``syndist generate`` through the command line, at a tiny size: the files the layout promises, readable."""
    from syndist.data import WoodScapeDataset

    out = tmp_path / "ws"
    result = _generate(out, "--sequences", "1", "--frames", "1", "--width", "32", "--height", "24",
                       "--cameras", "FV", "RV", "--supersample", "1", "--seed", "4")
    assert result.returncode == 0, result.stderr
    assert f"wrote {out}" in result.stdout
    for name in ("00000_FV", "00000_RV"):
        for path in (f"rgb_images/{name}.png", f"previous_images/{name}_prev.png", f"distance_gt/{name}.png",
                     f"semantic_annotations/gtLabels/{name}.png", f"calibration_data/calibration/{name}.json",
                     f"vehicle_data/rgb_images/{name}.json", f"pose_gt/{name}.json"):
            assert (out / path).is_file(), path
    dataset = WoodScapeDataset(out, size=None, crop=False)
    assert sorted(dataset.names) == ["00000_FV", "00000_RV"]
    assert dataset[0]["image"].shape == (3, 24, 32)


def test_generate_writes_a_kitti_dataset(tmp_path):
    from syndist.data import KittiRawDataset

    out = tmp_path / "kitti"
    result = _generate(out, "--layout", "kitti", "--sequences", "1", "--frames", "1", "--width", "32",
                       "--height", "16", "--supersample", "1")
    assert result.returncode == 0, result.stderr
    item = KittiRawDataset(out)[0]
    assert item["image"].shape == (3, 16, 32) and item["distance_gt"].shape == (1, 16, 32)


@pytest.mark.parametrize("options, message", [
    (["--width", "4"], "width"),
    (["--cameras", "XV"], "cameras"),
    (["--layout", "nuscenes"], "invalid choice"),
])
def test_generate_rejects_bad_options_with_a_message_and_a_nonzero_status(tmp_path, options, message):
    result = _generate(tmp_path / "bad", *options)
    assert result.returncode == 2
    assert message in result.stderr  # the configuration's ValueError, or argparse's usage error
    assert "Traceback" not in result.stderr


def test_export_onnx_size_that_is_not_width_x_height_is_named(tmp_path, capsys):
    for size in ("512by256", "512x", "64x64x3"):
        assert cli.main(["export-onnx", "--out", str(tmp_path / "m.onnx"), "--size", size]) == 2
        err = capsys.readouterr().err
        assert err == f"syndist export-onnx: --size: expected WIDTHxHEIGHT like 512x256, got {size!r}\n", err
    assert not (tmp_path / "m.onnx").exists()


def test_a_command_whose_module_is_not_built_says_which_chapter_builds_it():
    with pytest.raises(SystemExit, match=r"^syndist: syndist.no_such_module is not built yet \(it is exported by "
                                         r"chapter 99\)$"):
        cli._optional("syndist.no_such_module", "chapter 99")


def test_predict_reads_the_video_suffixes_of_predict(capsys):
    """`predict --help` lists syndist.predict.VIDEO_SUFFIXES (one list, appendix I's), and building the
    parser for another command imports neither syndist.predict nor torch."""
    from syndist.predict import VIDEO_SUFFIXES

    with pytest.raises(SystemExit):
        cli.main(["predict", "--help"])
    assert f"video file ({', '.join(VIDEO_SUFFIXES)})" in " ".join(capsys.readouterr().out.split())
    assert cli._video_suffixes() is VIDEO_SUFFIXES
    probe = "import sys; from syndist import cli; cli.build_parser('export'); print(sorted({'syndist.predict', " \
        "'torch'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert result.stdout == "[]\n", result.stdout + result.stderr
