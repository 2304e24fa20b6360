"""A training step ready for a GPU (appendix F): it reads no tensor value back to the host but on log steps,
``run.debug_checks`` turns the value checks back on, the loader is built once per run (persistent workers,
pinned memory for CUDA) and keeps the data order, and the camera's inverse table is solved by the loader."""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import pytest
import torch

import syndist
from syndist import train
from syndist.camera import FisheyeCamera
from syndist.config import load_config
from syndist.lens import inverse_rho_table, shared_inverse_rho_table
from syndist.masking import check_labels
from syndist.mtl import semantic_loss
from syndist.pipeline import BatchCollator, loader_options, to_device, worker_init
from syndist.train import NonFiniteLossError, Trainer
from syndist.validation import check_finite, check_positive, value_checks, value_checks_enabled
from tests.train_helpers import tiny_overrides

pytestmark = pytest.mark.usefixtures("one_thread")

PACKAGE = Path(syndist.__file__).resolve().parent
TORCH_DATA = Path(torch.utils.data.__file__).resolve().parent
READS = ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__", "__format__", "__array__")
"""``torch.Tensor``'s methods that bring a tensor's value to the host (on a GPU: wait for it)."""
FULL = ("model.use_attention=true", "model.use_semantic_head=true", "model.use_semantic_guidance=true",
        "masking.use_masking=true", "masking.start_epoch=1")
"""The whole network (attention, both heads, semantic guidance, uncertainty weighting) and the dynamic mask."""


class HostReads:
    """Counts the calls of :data:`READS` while ``active``, by the caller's place: ``ours`` those whose caller
    is syndist's code, ``torch`` every other, ``loading`` those made under the DataLoader (collating a batch:
    on the CPU, in a worker of a real run), counted apart. ``tensors`` keeps the tensors torch's code read."""

    def __init__(self, monkeypatch) -> None:
        self.active = False
        self.ours, self.torch, self.loading = collections.Counter(), collections.Counter(), collections.Counter()
        self.tensors: list[torch.Tensor] = []
        for name in READS:
            monkeypatch.setattr(torch.Tensor, name, self._counting(name, getattr(torch.Tensor, name)))

    def _counting(self, name, original):
        def read(tensor, *args, **kwargs):
            if self.active:
                frame = sys._getframe(1)
                caller = Path(frame.f_code.co_filename).resolve()
                where = f"{caller.name}:{frame.f_lineno} {frame.f_code.co_name} {name}"
                if self._loading(frame):
                    self.loading[where] += 1
                elif caller.is_relative_to(PACKAGE):
                    self.ours[where] += 1
                else:
                    self.torch[where] += 1
                    self.tensors.append(tensor)
            return original(tensor, *args, **kwargs)
        return read

    @staticmethod
    def _loading(frame) -> bool:
        while frame is not None:
            if Path(frame.f_code.co_filename).resolve().is_relative_to(TORCH_DATA):
                return True
            frame = frame.f_back
        return False


def _trainer(tmp_path, *extra) -> Trainer:
    return Trainer(load_config(None, tiny_overrides(tmp_path, *extra)))


def _step_counters(trainer: Trainer) -> set[int]:
    inner = getattr(trainer.optimizer, "optimizer", trainer.optimizer)  # Ranger: RAdam inside Lookahead
    return {id(state["step"]) for state in inner.state.values()}


@pytest.mark.parametrize("extra", [(), FULL], ids=["distance network", "whole network and mask"])
def test_a_training_step_reads_nothing_back_but_on_log_steps(tmp_path, monkeypatch, capsys, extra):
    # The loop of fit() itself: the reads from the start of update 2 (not a log step: 1 and 4 are) to the
    # start of update 3, the loop's bookkeeping and the next batch's loading included.
    trainer = _trainer(tmp_path, *extra, "run.log_every=4", "schedule.max_steps=3")
    reads = HostReads(monkeypatch)
    step = trainer.train_step
    calls = []

    def counted(micro_batches, read=True):
        calls.append(read)
        reads.active = trainer.step == 1
        return step(micro_batches, read=read)

    monkeypatch.setattr(trainer, "train_step", counted)
    trainer.fit()
    assert calls == [True, False, False]  # floats only on the log step
    with capsys.disabled():
        print(f"\n  host reads in one step ({'+'.join(extra) or 'distance network'}): syndist "
              f"{sum(reads.ours.values())}, torch {sum(reads.torch.values())} {dict(reads.torch)}, "
              f"loading the next batch {sum(reads.loading.values())}")
    assert dict(reads.ours) == {}
    # what torch reads is its optimiser's step counters: CPU tensors (on a GPU too, unless capturable)
    assert sum(reads.torch.values()) == len(_step_counters(trainer)) > 0
    assert {id(t) for t in reads.tensors} == _step_counters(trainer)
    assert all(t.device.type == "cpu" for t in reads.tensors)


def test_the_log_steps_read_every_step_since_the_last_read(tmp_path):
    # log_every = 3: steps 2 and 3 are read together at step 3, and the mask's epoch sums count every step
    trainer = _trainer(tmp_path, *FULL, "run.log_every=3", "schedule.max_steps=4")
    trainer.fit()
    logged = [r["step"] for r in trainer.history if "loss" in r]
    assert logged == [1, 3] and trainer.unread == []
    mask = [r["mask"] for r in trainer.history if "mask" in r]
    assert [m["updates"] for m in mask] == [4]  # the epoch's four updates, read at its end


def test_debug_checks_read_the_values_and_catch_a_nan(tmp_path, monkeypatch):
    for debug in (True, False):
        trainer = _trainer(tmp_path / str(debug), *FULL, f"run.debug_checks={str(debug).lower()}")
        batches = next(trainer.batches())
        reads = HostReads(monkeypatch)
        reads.active = True
        trainer.train_step(batches, read=False)
        reads.active = False
        if debug:  # every check of the step reads its value back: dozens
            assert sum(reads.ours.values()) > 20
            assert any("check_finite" in where for where in reads.ours)
        else:
            assert dict(reads.ours) == {}
        bad = [{**b, "input_image": b["input_image"] * float("nan")} for b in batches]
        if debug:  # the first check the NaN meets names its argument
            with pytest.raises(ValueError, match="expected finite values, got nan"):
                trainer.train_step(bad, read=False)
        else:  # nothing is checked in the step; the loss is read back with the next read, naming the step
            trainer.train_step(bad, read=False)
            with pytest.raises(NonFiniteLossError, match=r"^step 1: the loss is not finite \("):
                trainer.read_back()


def test_a_nan_between_log_steps_stops_at_the_next_read_naming_its_step(tmp_path, monkeypatch):
    # log every 4 steps, a checkpoint every 2: the loss of step 2 (the third update) is NaN, and so is every
    # one after it (the update was made); the run stops reading step 3, naming step 2, before checkpoint 4
    trainer = _trainer(tmp_path, "run.log_every=4", "run.checkpoint_every=2", "schedule.max_steps=6")
    forward = train.SynDistObjective.forward
    calls = {"n": 0}

    def poisoned(self, *args, **kwargs):
        loss, terms = forward(self, *args, **kwargs)
        calls["n"] += 1
        return (loss * float("nan"), terms) if calls["n"] == 3 else (loss, terms)

    monkeypatch.setattr(train.SynDistObjective, "forward", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"^step 2: the loss is not finite .*step_0000002\.pt$"):
        trainer.fit()
    assert train.latest_checkpoint(tmp_path).name == "step_0000002.pt" and calls["n"] == 4


# -- the value checks ----------------------------------------------------------------------------------------
def test_value_checks_off_skip_the_tensors_values_only():
    nan = torch.tensor([1.0, float("nan")])
    assert value_checks_enabled()
    with value_checks(False):
        assert not value_checks_enabled()
        check_finite("x", nan)
        check_positive("x", -nan.nan_to_num(1.0))
        check_labels("labels", torch.full((1, 2, 2), 12))
        semantic_loss(torch.zeros(1, 10, 2, 2), torch.zeros(1, 2, 2, dtype=torch.long))
        with pytest.raises(ValueError, match="^width: expected > 0, got -3$"):  # a number: on the host
            check_positive("width", -3)
        with pytest.raises(ValueError, match="^labels: expected B×H×W, got 2×2$"):  # shapes: always
            check_labels("labels", torch.zeros(2, 2, dtype=torch.long))
        with value_checks(True):
            with pytest.raises(ValueError, match=r"^x: expected finite values, got nan at index \(1,\)$"):
                check_finite("x", nan)
        assert not value_checks_enabled()
    assert value_checks_enabled()
    with pytest.raises(ValueError, match="^labels: expected class ids in 0…9, got 12$"):
        check_labels("labels", torch.full((1, 2, 2), 12))


# -- the loader ----------------------------------------------------------------------------------------------
def test_loader_options_pin_for_cuda_and_keep_workers():
    assert {k: v for k, v in loader_options(0, "cpu").items() if k in ("pin_memory", "persistent_workers")} == \
        {"pin_memory": False, "persistent_workers": False}
    cuda = loader_options(4, torch.device("cuda"))
    assert cuda["pin_memory"] and cuda["persistent_workers"] and cuda["num_workers"] == 4
    assert cuda["worker_init_fn"] is worker_init
    assert not loader_options(2)["pin_memory"] and loader_options(2, "cuda:1")["pin_memory"]


def test_the_loader_is_built_once_and_keeps_the_data_order(tmp_path, monkeypatch):
    # Three epochs from one loader with a persistent worker give the batches of three epochs from the
    # main process (each epoch's order and colour jitter), and no loader is built after the Trainer.
    built = []
    make_loader = train.make_loader
    monkeypatch.setattr(train, "make_loader", lambda *a, **k: built.append(k) or make_loader(*a, **k))
    orders = {}
    for workers in (0, 1):
        trainer = _trainer(tmp_path / str(workers), "schedule.epochs=3", f"data.workers={workers}")
        loader, built_before = trainer.train_loader, len(built)
        assert loader.persistent_workers == (workers > 0) and not loader.pin_memory
        orders[workers] = [[{k: v.clone() for k, v in b.items() if isinstance(v, torch.Tensor)} for b in group]
                           for group in trainer.batches()]
        assert trainer.train_loader is loader and len(built) == built_before
    assert len(orders[0]) == 3 * 4  # 8 samples in batches of 2, three epochs
    for group0, group1 in zip(*orders.values(), strict=True):  # a worker that missed the epoch: other jitter
        for a, b in zip(group0, group1, strict=True):
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# -- the camera's inverse table, solved by the loader --------------------------------------------------------
def _rig() -> FisheyeCamera:
    from syndist.woodscape import woodscape_camera

    cameras = [woodscape_camera(name).resize(64, 32) for name in ("FV", "MVL", "MVR", "RV")]
    return FisheyeCamera.cat([cameras[i] for i in (2, 0, 0, 3, 1, 2)])


def test_a_shared_table_is_the_batchs_own_and_is_solved_once(monkeypatch):
    rig = _rig()
    expected = inverse_rho_table(rig.k, rig.theta_max)
    cache = {}
    solved = []
    monkeypatch.setattr(syndist.lens, "inverse_rho_table",
                        lambda k, t: solved.append(len(k)) or inverse_rho_table(k, t))
    for _ in range(2):
        table = shared_inverse_rho_table(rig.k, rig.theta_max, cache)
        for name in ("theta", "delta", "step", "hard_interpolation", "hard_newton"):
            assert torch.equal(getattr(table, name), getattr(expected, name)), name
        assert (table.any_hard_interpolation, table.any_hard_newton) == (False, False)  # WoodScape's lenses
    assert solved == [4] and len(cache) == 1  # the four distinct lenses, solved once


def test_the_collated_camera_takes_its_table_to_the_device(monkeypatch):
    rig = _rig()
    expected = rig.rays()
    items = [{"camera": rig.select(i), "image": torch.zeros(3, 32, 64)} for i in range(len(rig))]
    batch = BatchCollator()(items)
    for module in (syndist.camera, syndist.lens):  # the camera solves its own table, the cache through lens
        monkeypatch.setattr(module, "inverse_rho_table", lambda *a: pytest.fail("solved again"))
    moved = to_device(batch, torch.device("cpu"))["camera"]
    assert moved is not batch["camera"] and torch.equal(moved.rays(), expected)
    with pytest.raises(pytest.fail.Exception, match="solved again"):  # another dtype: the numbers change
        batch["camera"].to(dtype=torch.float64).rays()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA: a step without synchronisation on a GPU")
def test_a_cuda_training_step_does_not_synchronise(tmp_path):
    trainer = _trainer(tmp_path, *FULL, "run.device=cuda", "data.workers=1", "run.log_every=100")
    assert trainer.train_loader.pin_memory
    updates = trainer.batches()
    trainer.train_step(next(updates), read=False)  # warm-up: cuDNN, the allocator
    batches = next(updates)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        trainer.train_step(batches, read=False)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert trainer.read_back()[-1]["loss"] > 0


def test_a_nan_pixel_reaches_the_sampler_as_the_border():
    # with the checks off a NaN distance may reach view synthesis: its grid must not carry the NaN on (the
    # CPU backward of the border-padded bilinear grid_sample crashes on one)
    from syndist.geometry import pixels_to_grid

    pixels = torch.tensor([[[[3.0, float("nan"), float("inf")]], [[float("nan"), 1.0, -float("inf")]]]])
    grid = pixels_to_grid(pixels.requires_grad_(), width=8, height=4)
    expected = torch.tensor([[[[2 * 3 / 7 - 1, 2.0], [2.0, 2 / 3 - 1], [2.0, -2.0]]]])  # 2u/(W−1) − 1, clamped
    assert torch.allclose(grid.detach(), expected, atol=1e-6, rtol=1e-6)


def test_a_table_says_once_whether_it_has_hard_cells():
    # ρ' = 300 − 80θ³ vanishes at θ_max (a square root there, which no straight line follows) and FV's does not
    k = torch.tensor([[300.0, 0.0, 0.0, -20.0], [339.749, -31.988, 48.275, -7.201]], dtype=torch.float64)
    camera = FisheyeCamera(k, 640.0, 480.0, 1.0, 1280, 966)
    table = camera.inverse_table()
    flags = [(bool(t.hard_interpolation.any()), bool(t.hard_newton.any())) for t in (table.rows(torch.tensor([i]))
                                                                                      for i in range(2))]
    assert flags[0] == (True, True) and flags[1] == (False, False)
    assert (table.any_hard_interpolation, table.any_hard_newton) == (True, True)
    fv = camera.select(1).inverse_table()
    assert (fv.any_hard_interpolation, fv.any_hard_newton) == (False, False)
