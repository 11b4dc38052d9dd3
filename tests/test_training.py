"""The training loop's guarantees: exact resume, slim and atomic checkpoints, non-finite steps, trainable
policies, parameter groups, export, and DDP on CPU (gloo)."""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path

import lightning as L
import pytest
import torch
from safetensors.torch import save_file
from torch.utils.data import default_collate

from conftest import REPO
from test_recipes import fast_overrides
from vggt_ft.backbone import VGGT, VGGTBackbone
from vggt_ft.backbone.trainable import LoRAConfig
from vggt_ft.backbone.weights import read_state_dict
from vggt_ft.checkpointing import SLIM_KEY, AtomicCheckpointIO
from vggt_ft.cli import main
from vggt_ft.data import SceneConfig, SceneDataModule, SyntheticScenes
from vggt_ft.optim import WarmupCosine, param_groups
from vggt_ft.tasks.base import NonFiniteLossError
from vggt_ft.tasks.geometry import GeometryLoss, GeometryTask

SMALL_SCENES = {"height": 28, "width": 28, "num_objects": 2, "num_tracks": 0}


def small_data(frames=(2, 3), max_images=4, num_scenes=6) -> SceneDataModule:
    train = SyntheticScenes(num_scenes, SceneConfig(**SMALL_SCENES), seed=0)
    val = SyntheticScenes(2, SceneConfig(num_frames=2, **SMALL_SCENES), seed=1000)
    return SceneDataModule(train=train, val=val, frames=frames, max_images=max_images, batch_size=2)


def trainer(tmp_path, **kwargs) -> L.Trainer:
    defaults = dict(max_steps=2, limit_val_batches=0, logger=False, enable_checkpointing=False,
                    enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path),
                    accelerator="cpu", devices=1)
    return L.Trainer(**{**defaults, **kwargs})


def tiny_weights(tmp_path) -> str:
    path = tmp_path / "tiny.safetensors"
    save_file(VGGT("tiny").state_dict(), str(path))
    return str(path)


# -- resume ----------------------------------------------------------------------------------------------------
class CrashAtStep(L.Callback):
    """Simulates a crash: raises once the optimiser has taken ``step`` steps (before that step's checkpoint)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step:
            raise RuntimeError("simulated crash")


def resume_run_argv(run, crash_at: int | None = None, resume: bool = False, num_scenes: int = 6,
                    extra: dict | None = None, callbacks: list[dict] = ()) -> list[str]:
    """`vggt-ft fit geometry` for 9 steps into ``run``, a checkpoint every 3; ``crash_at``: killed after that step;
    ``resume``: from its ``last.ckpt``; ``extra``: more overrides (e.g. the trainer's strategy); ``callbacks``: more
    callbacks (class_path / init_args)."""
    callbacks = [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                  "init_args": {"dirpath": str(run / "checkpoints"), "save_last": True, "every_n_train_steps": 3,
                                "save_top_k": -1}}, *callbacks]
    if crash_at is not None:
        callbacks.insert(0, {"class_path": "test_training.CrashAtStep", "init_args": {"step": crash_at}})
    data = {"class_path": "vggt_ft.data.SceneDataModule", "init_args": {
        "train": {"class_path": "vggt_ft.data.SyntheticScenes",
                  "init_args": {"num_scenes": num_scenes, "cfg_template": SMALL_SCENES}},
        "frames": [2, 3], "max_images": 4}}
    overrides = fast_overrides(run, steps=9, extra={"trainer.limit_val_batches": 0, "trainer.callbacks": callbacks,
                                                    "data": data, "trainer.val_check_interval": None, **(extra or {})})
    argv = ["fit", "geometry", overrides, f"--trainer.default_root_dir={run}"]
    if resume:
        argv.append(f"--ckpt_path={run / 'checkpoints' / 'last.ckpt'}")
    return argv


def _resume_run(tmp_path, name: str, crash_at: int | None = None, resume: bool = False):
    run = tmp_path / name
    return main(resume_run_argv(run, crash_at, resume)), run


def test_interrupted_and_resumed_run_ends_with_the_same_weights(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _resume_run(tmp_path, "straight")[0] == 0
    with pytest.raises(RuntimeError, match="simulated crash"):
        _resume_run(tmp_path, "crashed", crash_at=5)
    interrupted = torch.load(tmp_path / "crashed" / "checkpoints" / "last.ckpt", weights_only=False)
    assert interrupted["global_step"] == 3
    assert interrupted["loops"]["fit_loop"]["state_dict"].get("combined_loader"), "the loader position was not saved"
    assert _resume_run(tmp_path, "crashed", resume=True)[0] == 0
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.ckpt", weights_only=False)
    b = torch.load(tmp_path / "crashed" / "checkpoints" / "last.ckpt", weights_only=False)
    assert a["global_step"] == b["global_step"] == 9
    assert a["epoch"] >= 1, "the run should cross an epoch boundary"
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    for sa, sb in zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values()):
        assert torch.equal(sa["exp_avg"], sb["exp_avg"])


# -- checkpoints -----------------------------------------------------------------------------------------------
def test_frozen_backbone_checkpoints_leave_out_the_weights_file(tmp_path):
    weights = tiny_weights(tmp_path)
    task = GeometryTask(VGGTBackbone("tiny", weights=weights, trainable="frozen", verbose=False))
    t = trainer(tmp_path)
    t.fit(task, datamodule=small_data())
    path = tmp_path / "slim.ckpt"
    t.save_checkpoint(path)
    ckpt = torch.load(path, weights_only=False)
    assert not any(k.startswith("backbone.model.aggregator.") for k in ckpt["state_dict"])
    assert any(k.startswith("backbone.model.depth_head.") for k in ckpt["state_dict"])
    assert ckpt[SLIM_KEY]["path"].endswith("tiny.safetensors")
    assert not list(tmp_path.glob(".*.tmp"))

    loaded = GeometryTask.load_from_checkpoint(path, backbone=VGGTBackbone("tiny", weights=weights, verbose=False))
    for key, value in task.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key

    with pytest.raises(ValueError, match="weights"):
        GeometryTask.load_from_checkpoint(path, backbone=VGGTBackbone("tiny", verbose=False))
    other = tmp_path / "other" / "tiny.safetensors"  # same architecture, same size, other values
    other.parent.mkdir()
    save_file(VGGT("tiny").state_dict(), str(other))
    assert other.stat().st_size == Path(weights).stat().st_size
    with pytest.raises(ValueError, match="sha256"):
        GeometryTask.load_from_checkpoint(path, backbone=VGGTBackbone("tiny", weights=str(other), verbose=False))


def test_atomic_checkpoint_io_keeps_the_old_file_when_a_save_fails(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    path = tmp_path / "a.ckpt"
    io.save_checkpoint({"x": torch.ones(3)}, path)
    real_save = torch.save

    def broken(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError):
        io.save_checkpoint({"x": torch.zeros(3)}, path)
    monkeypatch.setattr(torch, "save", real_save)
    assert torch.equal(torch.load(path)["x"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["a.ckpt"]


# -- non-finite losses -------------------------------------------------------------------------------------------
class NaNLoss(GeometryLoss):
    def __init__(self, bad_calls: set[int]) -> None:
        super().__init__()
        self.bad_calls, self.calls = bad_calls, 0

    def forward(self, predictions, batch):
        out = super().forward(predictions, batch)
        if self.calls in self.bad_calls:
            out["loss"] = out["loss"] * float("nan")
        self.calls += 1
        return out


def test_a_non_finite_loss_skips_its_step_and_is_counted(tmp_path):
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False), loss=NaNLoss({0}))
    before = {k: v.clone() for k, v in task.state_dict().items()}
    trainer(tmp_path, max_steps=1).fit(task, datamodule=small_data())
    assert task.nonfinite_total == 1
    assert all(torch.equal(before[k], v) for k, v in task.state_dict().items()), "the NaN batch moved the weights"
    # Training goes on with the next (finite) batch.
    task.loss.bad_calls = set()
    trainer(tmp_path, max_steps=1).fit(task, datamodule=small_data())
    assert any(not torch.equal(before[k], v) for k, v in task.state_dict().items())
    assert all(torch.isfinite(v).all() for v in task.state_dict().values() if v.is_floating_point())


def test_non_finite_gradients_of_a_finite_loss_skip_the_step(tmp_path):
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False))
    weight = task.backbone.model.depth_head.scratch.output_conv2[0].weight
    weight.register_hook(lambda g: torch.full_like(g, float("inf")))  # an overflow in backward, every step
    before = {k: v.clone() for k, v in task.state_dict().items()}
    trainer(tmp_path, max_steps=2).fit(task, datamodule=small_data())
    assert task.nonfinite_total == 2
    assert all(torch.equal(before[k], v) for k, v in task.state_dict().items()), "an inf gradient was applied"


def test_several_non_finite_losses_in_a_row_stop_the_run(tmp_path):
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False), loss=NaNLoss({0, 1, 2}),
                        max_nonfinite_steps=3)
    with pytest.raises(NonFiniteLossError, match="3 steps in a row"):
        trainer(tmp_path, max_steps=5).fit(task, datamodule=small_data())


# -- trainable policies --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("policy,kwargs", [
    ("frozen", {}),
    ("last_k", {"last_k": 1}),
    ("patterns", {"patterns": ["aggregator.global_blocks.0.*"]}),
    ("lora", {"lora": LoRAConfig(rank=2, targets=["qkv"])}),
])
def test_policies_train_exactly_their_parameters(policy, kwargs, tmp_path):
    backbone = VGGTBackbone("tiny", trainable=policy, verbose=False, **kwargs)
    task = GeometryTask(backbone)
    trainable = {n for n, p in task.named_parameters() if p.requires_grad}
    before = {n: p.detach().clone() for n, p in task.named_parameters()}
    trainer(tmp_path, max_steps=2).fit(task, datamodule=small_data())
    changed = {n for n, p in task.named_parameters() if not torch.equal(before[n], p.detach())}
    assert changed <= trainable, f"frozen parameters changed: {sorted(changed - trainable)[:5]}"
    agg_trainable = {n for n in trainable if n.startswith("backbone.model.aggregator.")}
    agg_changed = {n for n in changed if n.startswith("backbone.model.aggregator.")}
    if policy == "frozen":
        assert not agg_trainable
        assert backbone.model.aggregator.training is False, "a frozen aggregator stays in eval mode"
    else:
        assert agg_changed, "the unfrozen backbone parameters did not move"
    if policy == "lora":
        assert all(".lora_" in n for n in agg_trainable)
    if policy == "last_k":
        last = backbone.config.depth - 1
        assert agg_trainable and all(f".frame_blocks.{last}." in n or f".global_blocks.{last}." in n
                                     for n in agg_trainable)
    assert any(n.startswith("backbone.model.depth_head.") for n in changed), "the heads did not train"


def test_parameter_groups_exclude_norms_biases_and_tokens_from_decay():
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False), backbone_lr_mult=0.1)
    groups = {g["name"]: g for g in param_groups(task, backbone_lr_mult=0.1)}
    assert set(groups) == {"backbone", "backbone_no_decay", "heads", "heads_no_decay"}
    names = {id(p): n for n, p in task.named_parameters()}
    no_decay = {names[id(p)] for g in ("backbone_no_decay", "heads_no_decay") for p in groups[g]["params"]}
    assert "backbone.model.aggregator.camera_token" in no_decay
    assert "backbone.model.aggregator.patch_embed.pos_embed" in no_decay
    params = dict(task.named_parameters())
    tokens = ("camera_token", "register_token", "pos_embed", "cls_token", "register_tokens", "empty_pose_tokens")
    assert all(params[n].ndim < 2 or n.endswith(tokens) for n in no_decay), "a matrix escaped weight decay"
    assert all(groups[g]["weight_decay"] == 0.0 for g in ("backbone_no_decay", "heads_no_decay"))
    assert groups["backbone"]["lr_mult"] == 0.1 and groups["heads"]["lr_mult"] == 1.0
    decayed = {names[id(p)] for g in ("backbone", "heads") for p in groups[g]["params"]}
    assert all(dict(task.named_parameters())[n].ndim >= 2 for n in decayed)


def test_warmup_then_cosine():
    opt = torch.optim.AdamW([{"params": [torch.nn.Parameter(torch.zeros(1))], "lr_mult": 0.5}], lr=1.0)
    sched = WarmupCosine(opt, warmup_steps=4, total_steps=14, min_lr_ratio=0.1)
    lrs = []
    for _ in range(15):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[:4] == pytest.approx([0.125, 0.25, 0.375, 0.5])
    assert lrs[4] == pytest.approx(0.5)
    assert lrs[9] == pytest.approx(0.5 * (0.1 + 0.9 * 0.5))
    assert lrs[14] == pytest.approx(0.05)


def test_warmup_cosine_restarts_at_each_phase():
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = WarmupCosine(opt, warmup_steps=2, total_steps=16, min_lr_ratio=0.0, restarts=[6])
    lrs = []
    for _ in range(16):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    # phase 1: steps 0..5, warm-up 2 then cosine over 4 steps; phase 2: steps 6..15, warm-up 2 then 8 cosine steps
    assert lrs[:2] == pytest.approx([0.5, 1.0]) and lrs[6:8] == pytest.approx([0.5, 1.0])
    assert lrs[4] == pytest.approx(0.5) and lrs[5] == pytest.approx(0.5 * (1 + math.cos(math.pi * 3 / 4)))
    assert lrs[12] == pytest.approx(0.5) and lrs[15] == pytest.approx(0.5 * (1 + math.cos(math.pi * 7 / 8)))
    assert WarmupCosine(opt, warmup_steps=2, total_steps=16).factor(6) < 1.0  # without restarts: one cosine


@pytest.mark.parametrize("restarts", [[0], [5, 3], [4, 4], [-2]])
def test_warmup_cosine_rejects_bad_restarts(restarts):
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    with pytest.raises(ValueError, match="increasing optimiser steps > 0"):
        WarmupCosine(opt, total_steps=10, restarts=restarts)


def test_warmup_cosine_restart_beyond_the_horizon_is_never_reached():
    # A run shortened by max_steps: the first phase's cosine still spans its own length, cut short.
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = WarmupCosine(opt, total_steps=4, restarts=[8])
    assert [sched.factor(s) for s in range(4)] == pytest.approx([0.5 * (1 + math.cos(math.pi * s / 8))
                                                                 for s in range(4)])


_SCHEDULERS = {
    "one_cycle": lambda opt: torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-2, total_steps=12, pct_start=0.3),
    "step": lambda opt: torch.optim.lr_scheduler.StepLR(opt, step_size=3, gamma=0.5),
    "cosine": lambda opt: torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=10),
    "lambda": lambda opt: torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1 / (step + 1)),
    "plateau": lambda opt: torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=0),
    "warmup_cosine": lambda opt: WarmupCosine(opt, warmup_steps=3, total_steps=12),
}


@pytest.mark.parametrize("name", sorted(_SCHEDULERS))
def test_backbone_lr_mult_holds_under_every_scheduler(name):
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False), backbone_lr_mult=0.1,
                        optimizer=partial(torch.optim.AdamW, lr=1e-3), lr_scheduler=_SCHEDULERS[name])
    config = task.configure_optimizers()
    opt, sched = config["optimizer"], config["lr_scheduler"]["scheduler"]
    lrs = {g["name"]: g for g in opt.param_groups}
    history = []
    for step in range(12):
        history.append((lrs["backbone"]["lr"], lrs["heads"]["lr"]))
        opt.step()
        sched.step(1.0) if name == "plateau" else sched.step()
    assert len({heads for _, heads in history}) > 1, "no schedule ran"
    for backbone, heads in history:
        assert backbone == pytest.approx(0.1 * heads, rel=1e-9)
    if name == "one_cycle":
        assert max(h for _, h in history) == pytest.approx(1e-2, rel=0.05)  # the heads peak at max_lr


def test_grad_clip_prefix_that_selects_nothing_fails_before_training(tmp_path):
    task = GeometryTask(VGGTBackbone("tiny", verbose=False), grad_clip={"backbone.model.agregator": 1.0})
    with pytest.raises(ValueError, match="agregator"):
        trainer(tmp_path).fit(task, datamodule=small_data())


# -- export ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("policy", ["lora", "full"])
def test_export_round_trips_into_from_pretrained(policy, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    weights = tiny_weights(tmp_path)
    flags = [f"--model.init_args.backbone.init_args.weights={weights}",
             f"--model.init_args.backbone.init_args.trainable={policy}"]
    if policy == "lora":
        flags.append("--model.init_args.backbone.init_args.lora={rank: 2, targets: [qkv, mlp]}")
    assert main(["fit", "geometry", fast_overrides(tmp_path), *flags]) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    out = tmp_path / "export" / "model.safetensors"
    assert main(["export", str(ckpt), "--out", str(out)]) == 0
    exported = VGGT.from_pretrained(out, config=out.with_name("model.config.json"))
    assert set(exported.state_dict()) == set(VGGT("tiny").state_dict()), "not the reference's names"
    from vggt_ft.export import load_task

    task = load_task(ckpt).eval()
    assert type(task) is GeometryTask  # the recipe's task, not the bare TaskModule
    assert task.backbone.trainable_policy == policy
    images = default_collate([SyntheticScenes(1, SceneConfig(num_frames=2, **SMALL_SCENES))[0]])["images"]
    exported.eval()
    with torch.no_grad():
        ours = task.backbone(images)
        theirs = exported(images)
    for key in ("pose_enc", "depth", "world_points"):
        torch.testing.assert_close(theirs[key], ours[key], rtol=1e-5, atol=1e-5)
    fresh = VGGT("tiny").eval()
    fresh.load_state_dict(read_state_dict(weights))
    with torch.no_grad():
        assert not torch.allclose(fresh(images)["depth"], theirs["depth"]), "the export holds no fine-tuning"


def test_export_of_an_nvs_checkpoint_writes_its_task_heads(tmp_path, monkeypatch, capsys):
    """NVS has modules of its own (ray embedding, RGB head): export rebuilds the recipe's task, so they load and go
    to <stem>.task.safetensors; and its progress bar names both steps."""
    from safetensors.torch import load_file

    monkeypatch.chdir(tmp_path)
    assert main(["fit", "nvs", fast_overrides(tmp_path)]) == 0
    out = tmp_path / "m.safetensors"
    assert main(["export", str(tmp_path / "run" / "checkpoints" / "last.ckpt"), "--out", str(out)]) == 0
    heads = load_file(str(tmp_path / "m.task.safetensors"))
    assert heads and all(name.startswith("nvs.") for name in heads)
    err = capsys.readouterr().err
    assert "reading last.ckpt" in err and "writing m.safetensors" in err and "2/2" in err


def test_export_of_a_checkpoint_without_a_recipe_says_so(tmp_path, capsys):
    task = GeometryTask(VGGTBackbone("tiny", verbose=False))
    t = trainer(tmp_path, max_steps=1)
    t.fit(task, datamodule=small_data())
    t.save_checkpoint(tmp_path / "python-api.ckpt")
    assert main(["export", str(tmp_path / "python-api.ckpt"), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "vggt-ft fit" in capsys.readouterr().err


def test_the_paper_preset_fits_on_cpu_with_tiny_weights(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    weights = tiny_weights(tmp_path)
    preset = REPO / "configs" / "paper" / "geometry-finetune.yaml"
    assert main(["fit", "geometry", str(preset), fast_overrides(tmp_path, steps=1),
                 "--model.init_args.backbone.init_args.config=tiny",
                 f"--model.init_args.backbone.init_args.weights={weights}",
                 "--data.init_args.frames=[2, 3]", "--data.init_args.max_images=4", "--data.init_args.num_workers=0",
                 "--trainer.accelerator=cpu", "--trainer.devices=1"]) == 0
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert SLIM_KEY in ckpt, "a frozen VGGT-1B-style backbone should not be copied into checkpoints"


# -- precision and logging -------------------------------------------------------------------------------------
def test_bf16_mixed_training_step_runs_on_cpu(tmp_path):
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False))
    before = {k: v.clone() for k, v in task.state_dict().items()}
    trainer(tmp_path, max_steps=1, precision="bf16-mixed").fit(task, datamodule=small_data())
    after = task.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert all(v.dtype == before[k].dtype for k, v in after.items()), "weights stay float32 under bf16 autocast"


@pytest.mark.parametrize("env,offline", [({}, True), ({"WANDB_API_KEY": "x"}, False), ({"WANDB_MODE": "online"}, False),
                                         ({"WANDB_MODE": "offline", "WANDB_API_KEY": "x"}, True)])
def test_wandb_is_offline_unless_the_environment_says_otherwise(env, offline, monkeypatch):
    from vggt_ft.loggers import _offline_by_default

    for key in ("WANDB_MODE", "WANDB_API_KEY"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert _offline_by_default() is offline


def test_ckpt_path_last_finds_the_recipe_checkpoint(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    overrides = fast_overrides(tmp_path, steps=2)
    assert main(["fit", "geometry", overrides]) == 0
    assert main(["fit", "geometry", overrides, "--trainer.max_steps=3", "--ckpt_path=last"]) == 0
    assert torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 3
