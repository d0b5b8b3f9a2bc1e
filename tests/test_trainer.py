"""Trainer: loss goes down, exact resume (with a deliberately wrong lr), gloo DDP, NaN stop, run folder.

A tiny model of our own stands in for StackFlow: it has what the trainer relies on (``training_losses``
with a loss generator, dropout on the global RNG, a data-dependent initialisation like ActNorm) and nothing
else, so these tests exercise the trainer alone.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
import yaml
from torch import nn
from torch.nn.utils import clip_grad_norm_
from torch.utils.data import Dataset, default_collate

from train.fit.checkpoints import load_checkpoint
from train.fit.run_dir import RunDir
from train.fit.trainer import EpochBatchSampler, Trainer, TrainerConfig

HAVE_TENSORBOARDX = importlib.util.find_spec("tensorboardX") is not None


class TinyData(Dataset):
    """y = x W + b + noise, a fixed draw from ``seed``; items are dicts like the real batches."""

    def __init__(self, n: int = 48, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 4, generator=g)
        w = torch.randn(4, 2, generator=g)
        self.y = self.x @ w + 0.5 + 0.05 * torch.randn(n, 2, generator=g)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i], "y": self.y[i], "sample_id": f"s{i:03d}"}


class TinyModel(nn.Module):
    """MLP with dropout, a data-initialised shift (ActNorm-like) and a sampled term drawn from ``generator``."""

    def __init__(self, nan_at_call: int | None = None):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Dropout(0.2), nn.Linear(16, 2))
        self.shift = nn.Parameter(torch.zeros(2))
        self.register_buffer("initialised", torch.tensor(False))
        self.nan_at_call = nan_at_call
        self.calls = 0

    def training_losses(self, batch, *, epoch: int, generator: torch.Generator | None) -> dict:
        x, y = batch["x"], batch["y"]
        if not bool(self.initialised):
            with torch.no_grad():  # from the first batch, as ActNorm does: differs from rank to rank
                self.shift.copy_(y.mean(0))
                self.initialised.fill_(True)
        pred = self.net(x) + self.shift
        noise = torch.randn(pred.shape, generator=generator, device=pred.device)
        mse = ((pred - y) ** 2).mean()
        sampled = 0.5 * ((pred + 0.1 * noise - y) ** 2).mean()
        if self.training:
            self.calls += 1
            if self.nan_at_call is not None and self.calls == self.nan_at_call:
                sampled = sampled * float("nan")
        return {
            "mse": mse,
            "sampled": sampled,
            "total": mse + sampled,
            "raw/epoch": torch.tensor(float(epoch)),
        }

    @torch.no_grad()
    def validation_metrics(self, batch) -> dict:
        err = (self.net(batch["x"]) + self.shift - batch["y"]).norm(dim=-1)
        return {"err": err}  # per sample (B,)


def tiny_config(**kw) -> TrainerConfig:
    base = dict(lr=3e-2, batch_size=8, max_epochs=3, drop_lr_at=2, seed=3, progress=False, val_batches=4)
    return TrainerConfig(**{**base, **kw})


def make_trainer(run: Path | None, cfg: TrainerConfig, **kw) -> Trainer:
    torch.manual_seed(cfg.seed)  # model init from the base seed, as train.fit.run does
    model = TinyModel(nan_at_call=kw.pop("nan_at_call", None))
    return Trainer(model, cfg, TinyData(), val_set=TinyData(16, seed=1), run_dir=run, **kw)


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def train_losses(run: Path) -> dict[int, float]:
    return {r["step"]: r["losses"]["total"] for r in read_log(run) if r["kind"] == "train"}


def test_sampler_order_depends_on_seed_and_epoch_and_skip_resumes_it():
    full = list(EpochBatchSampler(20, 4, seed=1, epoch=2))
    assert sorted(i for b in full for i in b) == list(range(20))
    assert full == list(EpochBatchSampler(20, 4, seed=1, epoch=2))
    assert full != list(EpochBatchSampler(20, 4, seed=1, epoch=3))
    assert list(EpochBatchSampler(20, 4, seed=1, epoch=2, skip=3)) == full[3:]
    # two ranks: disjoint slices of one permutation, cut to a multiple of the world size
    r0 = [
        i for b in EpochBatchSampler(21, 2, seed=1, epoch=0, rank=0, world_size=2, drop_last=False) for i in b
    ]
    r1 = [
        i for b in EpochBatchSampler(21, 2, seed=1, epoch=0, rank=1, world_size=2, drop_last=False) for i in b
    ]
    assert len(r0) == len(r1) == 11 and set(r0) | set(r1) == set(range(21))


def test_tiny_run_lowers_the_loss_and_fills_the_run_folder(tmp_path):
    run = tmp_path / "run"
    cfg = tiny_config(max_epochs=6, drop_lr_at=4, tensorboard=HAVE_TENSORBOARDX)
    result = make_trainer(run, cfg, mix={"sources": ["tiny"]}).fit()
    steps = train_losses(run)
    assert result.global_step == 6 * (48 // 8) == max(steps)
    first, last = [steps[s] for s in (1, 2, 3)], [steps[s] for s in (34, 35, 36)]
    assert sum(last) < 0.2 * sum(first), (first, last)
    # lr drop ×0.1 from epoch 4 (0-based) on
    lrs = {r["epoch"]: r["lr"] for r in read_log(run) if r["kind"] == "train"}
    assert lrs[3] == pytest.approx(3e-2) and lrs[4] == pytest.approx(3e-3) and lrs[5] == pytest.approx(3e-3)
    # the epoch is passed to the losses
    assert [r["losses"]["raw/epoch"] for r in read_log(run) if r["kind"] == "train"][::6] == [
        0,
        1,
        2,
        3,
        4,
        5,
    ]
    vals = [r for r in read_log(run) if r["kind"] == "val"]
    assert len(vals) == 6 and {"val/total", "val/mse", "val/metric/err"} <= set(vals[-1]["metrics"])
    # validation weighs the losses as the epoch it follows did (loss_trans switches on in step)
    assert [v["metrics"]["val/raw/epoch"] for v in vals] == [0, 1, 2, 3, 4, 5]
    # the run folder
    rd = RunDir(run)
    for path in (
        rd.config,
        rd.command,
        rd.environment,
        rd.mix,
        rd.log,
        rd.last_checkpoint,
        rd.best_checkpoint,
    ):
        assert path.is_file(), path
    if HAVE_TENSORBOARDX:
        assert any(rd.tb.iterdir()), "no TensorBoard event file"
    assert yaml.safe_load(rd.config.read_text())["trainer"]["lr"] == 3e-2
    env = json.loads(rd.environment.read_text())
    assert "torch" in env["packages"] and env["git_commit"]
    assert json.loads(rd.mix.read_text()) == {"sources": ["tiny"]}
    best = json.loads(rd.best_record.read_text())
    assert best["value"] == min(v["metrics"]["val/total"] for v in vals)
    state = load_checkpoint(rd.last_checkpoint)  # weights_only=True
    assert state["epoch"] == 6 and state["batch_in_epoch"] == 0 and state["global_step"] == 36
    assert json.loads(state["mix"]) == {"sources": ["tiny"]}
    # a second fresh start into the same folder is refused
    with pytest.raises(FileExistsError, match="--resume"):
        make_trainer(run, tiny_config()).fit()


def test_step_lr_drop_lands_mid_epoch_and_survives_a_resume(tmp_path):
    """drop_lr_at_step=10 with 6 steps per epoch: steps 1-10 at the base rate, 11 on at a tenth, inside
    epoch 1; a run stopped at step 8 and resumed logs the same rates and losses as one straight run."""
    cfg = tiny_config(max_epochs=3, drop_lr_at=None, drop_lr_at_step=10)
    straight = tmp_path / "straight"
    make_trainer(straight, cfg).fit()
    lrs = {r["step"]: r["lr"] for r in read_log(straight) if r["kind"] == "train"}
    assert all(lrs[s] == pytest.approx(3e-2) for s in range(1, 11))
    assert all(lrs[s] == pytest.approx(3e-3) for s in range(11, 19))
    broken = tmp_path / "broken"
    make_trainer(broken, tiny_config(max_epochs=3, drop_lr_at=None, drop_lr_at_step=10, max_steps=8)).fit()
    make_trainer(broken, cfg).fit(resume=True)
    assert {r["step"]: r["lr"] for r in read_log(broken) if r["kind"] == "train"} == lrs
    assert train_losses(broken) == train_losses(straight)
    with pytest.raises(ValueError, match="drop_lr_at_step"):
        TrainerConfig(drop_lr_at_step=-1)


def test_resume_mid_epoch_continues_exactly_and_overrides_a_wrong_lr(tmp_path):
    cfg = tiny_config(max_epochs=3)
    straight = tmp_path / "straight"
    ref = make_trainer(straight, cfg)
    ref.fit()
    # interrupted after 8 steps (epoch 1, batch 2 of 6), then rebuilt with a wrong learning rate
    broken = tmp_path / "broken"
    make_trainer(broken, tiny_config(max_epochs=3, max_steps=8)).fit()
    state = load_checkpoint(broken / "checkpoints" / "last.pt")
    assert (state["epoch"], state["batch_in_epoch"], state["global_step"]) == (1, 2, 8)
    resumed = make_trainer(broken, tiny_config(max_epochs=3, lr=0.5))
    assert resumed.config.lr == 0.5
    with pytest.warns(UserWarning, match="checkpoint's learning rate"):
        result = resumed.fit(resume=True)
    assert result.global_step == 18
    assert resumed.base_lr == pytest.approx(3e-2)  # the checkpoint's lr, not the rebuilt trainer's
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(3e-3)  # after the drop at epoch 2
    a, b = train_losses(straight), train_losses(broken)
    assert sorted(b) == list(range(1, 19))  # no duplicated or missing steps in the log
    for step in range(9, 19):
        assert a[step] == b[step], (step, a[step], b[step])
    for (name, p), q in zip(ref.model.named_parameters(), resumed.model.parameters()):
        assert torch.equal(p, q), name
    # the losses do depend on the learning rate: a run at the wrong one differs at the next step
    wrong = tmp_path / "wrong"
    make_trainer(wrong, tiny_config(max_epochs=2, lr=0.5)).fit()
    assert train_losses(wrong)[9] != a[9]


@pytest.mark.parametrize(("grad_clip", "fused"), [(0.05, True), (10.0, True), (0.0, True), (0.05, False)])
def test_steps_match_stock_clip_grad_norm_and_per_tensor_adamw(grad_clip, fused):
    # The reference: torch's clip_grad_norm_ (which always scales) and the per-tensor-loop AdamW, on a copy
    # of the model fed the same RNG states; the trainer's steps must agree (the fused kernel to rounding).
    trainer = make_trainer(None, tiny_config(grad_clip=grad_clip, fused_adamw=fused))
    ref = copy.deepcopy(trainer.model)
    trainer._build(resume=False)
    assert bool(trainer.optimizer.param_groups[0]["fused"]) == fused
    ref_opt = torch.optim.AdamW(ref.parameters(), lr=3e-2, weight_decay=1e-4, foreach=False, fused=False)
    ref_gen = torch.Generator().manual_seed(0)
    batch = default_collate([TinyData()[i] for i in range(8)])
    norms = []
    for _ in range(3):
        rng, gen_state = torch.get_rng_state(), trainer.loss_generator.get_state()
        values = trainer._step(batch)
        torch.set_rng_state(rng)
        ref_gen.set_state(gen_state)
        ref_opt.zero_grad(set_to_none=True)
        total = ref.training_losses(batch, epoch=0, generator=ref_gen)["total"]
        # the same draws (the states were replayed); after a fused step the weights, hence the loss, are a
        # rounding apart (bit-equal on some CPUs, not on others)
        if fused:
            assert total.item() == pytest.approx(values["total"], rel=1e-6)
        else:
            assert total.item() == values["total"]
        total.backward()
        norms.append(float(clip_grad_norm_(ref.parameters(), grad_clip or math.inf, foreach=False)))
        ref_opt.step()
        assert values["grad_norm"] == pytest.approx(norms[-1], rel=1e-6)
        for p, q in zip(trainer.model.parameters(), ref.parameters()):
            if fused:  # one rounding apart per step; a clipping slip would be ×0.04 here
                torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-7)  # clipped as stock
                torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7)
            else:  # the loop kernel and the same clipping arithmetic: bit for bit
                assert torch.equal(p.grad, q.grad) and torch.equal(p, q)
    # the cases cover both sides of the clip: scaled at 0.05, untouched at 10 and with clipping off
    assert all(n > 0.05 for n in norms) and all(n < 10.0 for n in norms), norms


def test_resume_keeps_the_adamw_kernel_of_the_checkpoint(tmp_path):
    run = tmp_path / "run"
    make_trainer(run, tiny_config(max_epochs=2, max_steps=3, fused_adamw=False)).fit()
    resumed = make_trainer(run, tiny_config(max_epochs=2))  # fused by default
    resumed.fit(resume=True)
    assert not resumed.optimizer.param_groups[0]["fused"]


def test_nan_loss_names_step_and_term_and_keeps_the_last_good_checkpoint(tmp_path):
    run = tmp_path / "run"
    trainer = make_trainer(run, tiny_config(max_epochs=3), nan_at_call=9)  # epoch 1, batch 3
    with pytest.raises(FloatingPointError, match=r"step 9 .*epoch 1, batch 2.*'sampled'") as info:
        trainer.fit()
    assert "last good checkpoint" in str(info.value)
    state = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert state["global_step"] == 6 and state["epoch"] == 1  # the end of epoch 0
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
    assert max(train_losses(run)) == 8  # the bad step is not logged as a success


@pytest.mark.skipif(
    HAVE_TENSORBOARDX, reason="tensorboardX is installed: the missing-package error cannot occur"
)
def test_tensorboard_without_tensorboardx_says_how_to_install_it(tmp_path):
    with pytest.raises(ImportError, match="pip install tensorboardX"):
        make_trainer(tmp_path / "run", tiny_config(tensorboard=True)).fit()


def test_missing_checkpoint_on_resume_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="cannot resume"):
        make_trainer(tmp_path / "none", tiny_config()).fit(resume=True)


def test_amp_on_the_cpu_warns_and_trains_in_float32(tmp_path):
    with pytest.warns(UserWarning, match="CUDA only"):
        result = make_trainer(None, tiny_config(max_epochs=1, amp=True, device="cpu")).fit()
    assert result.global_step == 6


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="batch_size"):
        TrainerConfig(batch_size=0)
    with pytest.raises(ValueError, match="lr_drop_factor"):
        TrainerConfig(lr_drop_factor=0.0)


# --- DDP -------------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        trainer = make_trainer(Path(out) / "run", tiny_config(max_epochs=2, device="cpu"))
        result = trainer.fit()
        torch.save(
            {"state": trainer.model.state_dict(), "steps": result.global_step}, Path(out) / f"rank{rank}.pt"
        )
    finally:
        dist.destroy_process_group()


def test_two_process_gloo_ddp_run_keeps_replicas_equal(tmp_path):
    # fork: the children inherit the imported torch (a spawn re-imports it, ~10 s on a busy 2-core machine)
    mp.start_processes(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, start_method="fork")
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert r0["steps"] == r1["steps"] == 2 * (48 // 2 // 8)  # each rank reads half the epoch
    for k, v in r0["state"].items():
        assert torch.allclose(v.float(), r1["state"][k].float(), atol=1e-6), k
    # the replicas trained (they moved away from the common start) and only rank 0 wrote
    log = read_log(tmp_path / "run")
    assert len([r for r in log if r["kind"] == "train"]) == r0["steps"]
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert state["world_size"] == 2 and len(state["rng"]) == 2
    assert not torch.equal(state["rng"][0]["loss_generator"], state["rng"][1]["loss_generator"])


# --- the real model, through the command-line entry point ----------------------------------------------

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"


@pytest.mark.parametrize("name", ["behave", "behave_aug", "intercap", "cpu_small", "cpu_tiny"])
def test_shipped_configs_load_with_the_release_schedule(name):
    from train.fit.run import load_run_config

    cfg = load_run_config(CONFIGS / f"{name}.yaml")
    schedule = (cfg.trainer.max_epochs, cfg.trainer.drop_lr_at, cfg.losses.trans_begin_epoch)
    expected = {"behave": (200, 180, 30), "behave_aug": (200, 180, 30), "intercap": (40, 30, 10)}
    if name in expected:  # docs/method.md §6.3
        assert schedule == expected[name]
        assert (cfg.trainer.lr, cfg.trainer.weight_decay, cfg.trainer.grad_clip) == (1e-4, 1e-4, 10.0)
        assert (cfg.trainer.batch_size, cfg.trainer.seed, cfg.model.backbone) == (32, 7, "resnet50")
    assert bool(cfg.data.augmented) == (name in ("behave_aug", "cpu_small", "cpu_tiny"))
    if name == "behave_aug":
        assert cfg.data.aug_ratio == 0.5


def test_cli_errors_name_the_key_and_the_missing_latent_file(tmp_path):
    from hoi.config import ConfigError
    from hoi.latent import LatentSpaceFormatError
    from train.cli import main
    from train.fit.run import build_run, load_run_config, parse_data_specs

    with pytest.raises(ConfigError, match="lrr"):
        load_run_config(CONFIGS / "cpu_tiny.yaml", ["trainer.lrr=1"])
    with pytest.raises(ConfigError, match="latent"):
        build_run(load_run_config(CONFIGS / "cpu_tiny.yaml", ["latent=null"]))
    with pytest.raises(LatentSpaceFormatError, match="invoke pca"):
        build_run(load_run_config(CONFIGS / "cpu_tiny.yaml", [f"latent={tmp_path}/none.safetensors"]))
    assert main(["train", "--config", str(CONFIGS / "cpu_tiny.yaml"), "trainer.nope=1"]) == 2
    assert parse_data_specs(["behave:/b", "suite:/s", "real=suite:/r", "augmented=behave:/x"]) == (
        ("behave:/b", "suite:/r"),
        ("suite:/s", "behave:/x"),
    )


@pytest.mark.slow  # renders a tiny set and fits its latent space; ~1 min on a free 2-core machine
def test_stackflow_tiny_run_lowers_the_loss(tmp_path):
    from conftest import render_tiny_training_set

    from train.fit.run import train_main

    data, latent = render_tiny_training_set(tmp_path)
    run = tmp_path / "run"
    overrides = [
        f"latent={latent}",
        "data.test_fraction=0.0",
        "trainer.max_epochs=6",
        "trainer.drop_lr_at=null",
        "trainer.val_every=0",
    ]
    result = train_main(CONFIGS / "cpu_tiny.yaml", data=[f"suite:{data}"], out=run, overrides=overrides)
    steps = train_losses(run)
    assert result.global_step == len(steps) == 6
    first, last = (steps[1] + steps[2]) / 2, (steps[5] + steps[6]) / 2
    assert last < 0.7 * first, steps
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert "net.backbone.conv1.weight" in state["model"] and json.loads(state["mix"])["train"]["counts"]
