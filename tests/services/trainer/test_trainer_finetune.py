"""Fine-tuning: loss goes down, eta weights GP samples, freezing per step, kill-and-resume is exact."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.model.nets import build_model
from services.trainer.augment import AugmentConfig, augment_crops
from services.trainer.finetune import (
    CropData,
    FinetuneConfig,
    Finetuner,
    StepConfig,
    StepLoss,
    TrainError,
    batch_indices,
    evaluate,
    set_trainable,
    split_validation,
    to_tensors,
)
from services.trainer.synthetic import make_synthetic_job

torch.set_num_threads(1)
CLASSES = ["a", "b", "c"]


def tiny_cfg(iters=(4, 4, 4), batch=8, seed=0, checkpoint_every=3) -> FinetuneConfig:
    return FinetuneConfig(
        steps=(
            StepConfig("depth", batch, 1e-2, 5e-4, iters[0]),
            StepConfig("both", batch, 1e-3, 5e-4, iters[1]),
            StepConfig("fusion", batch, 5e-3, 5e-4, iters[2]),
        ),
        seed=seed,
        checkpoint_every=checkpoint_every,
    )


def job_data(eta=1.0, per_class=8, side=32) -> CropData:
    job, crops = make_synthetic_job(CLASSES, per_class=per_class, side=side, eta=eta)
    return CropData.from_samples(job.samples, crops, job.classes, job.eta)


def model(seed=0):
    torch.manual_seed(seed)
    return build_model("lite", CLASSES)


def test_tiny_run_lowers_the_loss():
    data = job_data(per_class=8)
    m = model()
    before = evaluate(m, data)
    cfg = tiny_cfg(iters=(25, 10, 25), batch=12)
    res = Finetuner(m, data, cfg).run()
    after = evaluate(m, data)
    assert after["loss"] < before["loss"] * 0.8, (before, after)
    assert np.mean(res.losses["depth"][-5:]) < np.mean(res.losses["depth"][:5])
    assert after["acc"] > before["acc"]


@pytest.mark.parametrize("step", ["depth", "both", "fusion"])
def test_eta_weights_gp_samples_in_the_gradient(step):
    eta = 0.3
    data = job_data(eta=eta, per_class=4)
    m = model()
    set_trainable(m, step)
    m.eval()  # deterministic forward: no dropout, BN running stats (so subsets see the same function)
    idx = np.arange(len(data))
    rgb, d, y, w = to_tensors(data, idx, m.input_size, None, None)
    gp = torch.tensor([s == "gp" for s in data.sources])
    assert gp.any() and (~gp).any()
    assert torch.allclose(w[gp], torch.full_like(w[gp], eta)) and torch.all(w[~gp] == 1)
    params = [p for p in m.parameters() if p.requires_grad]

    def grads(loss):
        return torch.autograd.grad(loss, params, allow_unused=True)

    loss_mod = StepLoss(m, step)
    g_all = grads(loss_mod(rgb, d, y, w))

    # the paper's sum: manual -log p + eta * GP -log p, divided by the batch size
    def subset_sum(mask):
        ones = torch.ones(int(mask.sum()))
        return loss_mod(rgb[mask], d[mask], y[mask], ones) * int(mask.sum())

    g_man, g_gp = grads(subset_sum(~gp)), grads(subset_sum(gp))
    b = len(idx)
    for ga, gm, gg in zip(g_all, g_man, g_gp, strict=True):
        if ga is None:
            continue
        assert torch.allclose(ga, (gm + eta * gg) / b, atol=1e-6, rtol=1e-4)

    # eta = 0: GP samples contribute nothing
    w0 = torch.where(gp, torch.zeros_like(w), w)
    for g0, gm in zip(grads(loss_mod(rgb, d, y, w0)), g_man, strict=True):
        if g0 is not None:
            assert torch.allclose(g0, gm / b, atol=1e-6, rtol=1e-4)


def test_weighted_loss_value_matches_the_formula():
    from services.trainer.finetune import weighted_nll

    logits = torch.randn(6, 3)
    y = torch.tensor([0, 1, 2, 0, 1, 2])
    w = torch.tensor([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
    nll = -F.log_softmax(logits, 1)[torch.arange(6), y]
    expect = (nll[:3].sum() + 0.5 * nll[3:].sum()) / 6
    assert torch.allclose(weighted_nll(logits, y, w), expect)


FROZEN = {
    "depth": ("rgb.", "rgb_head.", "fusion.", "depth.fc8."),
    "both": ("fusion.", "depth.fc8."),
    "fusion": ("rgb.", "depth.", "rgb_head.", "depth_head."),
}


@pytest.mark.parametrize("step", ["depth", "both", "fusion"])
def test_freezing_leaves_frozen_parameters_unchanged(step):
    data = job_data(per_class=4)
    m = model()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    cfg = FinetuneConfig(steps=(StepConfig(step, 6, 1e-2, 5e-4, 3),))
    Finetuner(m, data, cfg).run()
    after = m.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    frozen = {k for k in before if k.startswith(FROZEN[step])}
    assert frozen and not (changed & frozen), sorted(changed & frozen)  # parameters and BN buffers alike
    trainable = {k for k in before if k.endswith("weight") and not k.startswith(FROZEN[step])}
    assert trainable and trainable <= changed | {k for k in trainable if "bn" in k}
    assert any(
        k.startswith({"depth": "depth_head.", "both": "rgb_head.", "fusion": "fusion."}[step])
        for k in changed
    )


def test_batches_are_a_pure_function_of_seed_step_iteration():
    a = batch_indices(10, 4, 0, 1, 7)
    assert np.array_equal(a, batch_indices(10, 4, 0, 1, 7))
    assert not np.array_equal(a, batch_indices(10, 4, 1, 1, 7))
    # one epoch covers every sample once
    ep = np.concatenate([batch_indices(12, 4, 0, 0, i) for i in range(3)])
    assert sorted(ep) == list(range(12))


RESUME_SCRIPT = textwrap.dedent(
    """
    import os, signal, sys, torch
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from test_trainer_finetune import job_data, model, tiny_cfg
    from services.trainer.finetune import Finetuner
    kill_at = int(sys.argv[2])
    def progress(stage, it, total, loss):
        if stage == "both" and it == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)   # no cleanup, no flush: a real kill
    m = model()
    Finetuner(m, job_data(), tiny_cfg(), checkpoint=sys.argv[1], run_id="job-1", progress=progress).run()
    torch.save(m.state_dict(), sys.argv[1] + ".final")
    """
)


def test_kill_and_resume_gives_the_same_weights(tmp_path: Path):
    ref = model()
    Finetuner(ref, job_data(), tiny_cfg()).run()

    ckpt = tmp_path / "finetune.pt"
    script = tmp_path / "run.py"
    script.write_text(RESUME_SCRIPT.format(tests=str(Path(__file__).parent)))
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run(
        [sys.executable, str(script), str(ckpt), "2"], env=env, capture_output=True, timeout=120
    )
    assert p.returncode == -signal.SIGKILL, p.stderr.decode()[-2000:]
    assert ckpt.exists()  # checkpoint at depth's end (iteration 4 of 4); "both" was killed at 2 (every 3)

    resumed = model(seed=123)  # different init: the checkpoint must carry everything
    res = Finetuner(resumed, job_data(), tiny_cfg(), checkpoint=ckpt, run_id="job-1").run()
    assert res.resumed_from == ("both", 0)
    for k, v in ref.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k


def test_checkpoint_of_another_job_is_ignored(tmp_path: Path):
    ckpt = tmp_path / "c.pt"
    m = model()
    Finetuner(m, job_data(), tiny_cfg(iters=(2, 0, 0)), checkpoint=ckpt, run_id="job-a").run()
    res = Finetuner(model(), job_data(), tiny_cfg(iters=(2, 0, 0)), checkpoint=ckpt, run_id="job-b").run()
    assert res.resumed_from is None


def test_bad_samples_name_the_field():
    job, crops = make_synthetic_job(CLASSES, per_class=2, side=16)
    with pytest.raises(TrainError, match="label"):
        CropData.from_samples(job.samples, crops, ["a", "b"], 1.0)
    crops.pop(job.samples[0].proposal_id)
    with pytest.raises(TrainError, match="no crop"):
        CropData.from_samples(job.samples, crops, CLASSES, 1.0)
    with pytest.raises(ValueError, match="batch_size"):
        StepConfig("depth", 0, 1e-2, 0.0, 1)


def test_validation_split_holds_out_manual_labels_only():
    data = job_data(per_class=20)
    cfg = FinetuneConfig(steps=(), val_fraction=0.2)
    tr, va = split_validation(data, cfg)
    assert len(va) > 0 and len(set(tr) & set(va)) == 0 and len(tr) + len(va) == len(data)
    assert all(data.sources[i] != "gp" for i in va)


def test_depth_scale_is_normalised_to_millimetres():
    job, crops = make_synthetic_job(CLASSES, per_class=1, side=16)
    pid = job.samples[0].proposal_id
    rgb, d, _ = crops[pid]
    crops[pid] = (rgb, (d // 2).astype(np.uint16), 0.002)  # same metres, another unit
    data = CropData.from_samples(job.samples, crops, CLASSES, 1.0)
    assert np.abs(data.depth[0].astype(int) - (d // 2).astype(int) * 2).max() <= 1


def test_augmentation_keeps_shapes_holes_and_registration():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)
    depth = rng.integers(500, 900, (3, 32, 32)).astype(np.uint16)
    depth[:, :, :5] = 0
    a_rgb, a_d = augment_crops(rgb, depth, 0.001, np.random.default_rng(1), AugmentConfig())
    assert a_rgb.shape == rgb.shape and a_rgb.dtype == np.uint8 and a_d.dtype == np.uint16
    # a pure flip mirrors both modalities identically
    flip = AugmentConfig(
        flip_prob=1.0,
        max_shift_frac=0.0,
        scale_range=(1.0, 1.0),
        brightness=0,
        contrast=0,
        saturation=0,
        hue=0,
        grey_prob=0,
        depth_noise_m=0,
        depth_dropout=0,
    )
    f_rgb, f_d = augment_crops(rgb, depth, 0.001, np.random.default_rng(1), flip)
    assert np.array_equal(f_rgb, rgb[:, :, ::-1]) and np.array_equal(f_d, depth[:, :, ::-1])
    # noise never invents readings in holes; dropout removes some
    noisy = AugmentConfig(
        flip_prob=0, max_shift_frac=0, scale_range=(1, 1), depth_noise_m=0.005, depth_dropout=0.1
    )
    _, n_d = augment_crops(rgb, depth, 0.001, np.random.default_rng(2), noisy)
    assert np.all(n_d[:, :, :5] == 0)
    assert 0.05 < (n_d[:, :, 5:] == 0).mean() < 0.15
    with pytest.raises(ValueError, match="flip_prob"):
        AugmentConfig(flip_prob=2)


def test_hue_rotation_changes_hue_not_brightness_and_grey_removes_colour():
    import cv2

    rgb = np.zeros((2, 16, 16, 3), np.uint8)
    rgb[..., 0] = 200  # saturated red
    depth = np.full((2, 16, 16), 700, np.uint16)
    still = dict(flip_prob=0, max_shift_frac=0, scale_range=(1, 1), brightness=0, contrast=0, saturation=0,
                 depth_noise_m=0, depth_dropout=0)  # fmt: skip
    h_rgb, h_d = augment_crops(rgb, depth, 0.001, np.random.default_rng(3),
                               AugmentConfig(hue=0.5, grey_prob=0, **still))  # fmt: skip
    hue = lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2HSV)[..., 0].astype(int)  # noqa: E731
    turned = [min(abs(hue(h_rgb[i]) - hue(rgb[i])).max(), 180 - abs(hue(h_rgb[i]) - hue(rgb[i])).max())
              for i in range(2)]  # fmt: skip
    assert max(turned) > 5  # some crop's hue moved
    assert np.abs(h_rgb.max(-1).astype(int) - 200).max() <= 2  # the HSV value (brightness) stays
    assert np.array_equal(h_d, depth)  # depth untouched
    g_rgb, _ = augment_crops(rgb, depth, 0.001, np.random.default_rng(3), AugmentConfig(hue=0, grey_prob=1.0, **still))
    assert np.all(g_rgb.max(-1) - g_rgb.min(-1) <= 1)
    with pytest.raises(ValueError, match="augment.hue"):
        AugmentConfig(hue=0.7)


def test_gpu_preset_is_the_paper_schedule():
    from services.trainer.finetune import preset

    gpu = preset("gpu")
    assert [s.name for s in gpu.steps] == ["depth", "both", "fusion"]
    assert [s.batch_size for s in gpu.steps] == [64, 32, 32]
    assert [s.lr for s in gpu.steps] == [1e-2, 1e-3, 5e-4]
    assert [s.iterations for s in gpu.steps] == [20_000, 10_000, 5_000]
    assert all(s.weight_decay == 5e-4 for s in gpu.steps)
    cpu = preset("cpu")
    assert sum(s.iterations for s in cpu.steps) < 1000
    with pytest.raises(ValueError, match="preset"):
        preset("tpu")


def test_shrunk_crops_keep_the_job_and_reach_the_work_side():
    data = job_data(side=64)
    small = data.shrunk(32)
    assert small.rgb.shape[1:] == (32, 32, 3) and small.depth.shape[1:] == (32, 32)
    assert small.rgb.dtype == np.uint8 and small.depth.dtype == np.uint16
    assert np.array_equal(small.labels, data.labels) and small.proposal_ids == data.proposal_ids
    # nearest keeps depth readings real: every value of the small crop exists in the large one
    assert set(np.unique(small.depth[0])) <= set(np.unique(data.depth[0]))
    assert data.shrunk(64) is data  # already small enough: nothing copied


def test_bn_recalibration_of_one_stream_equals_the_whole_forward():
    """Recalibrating the depth step's BN runs only the Depth-Net; the statistics are those of a full pass."""
    from services.trainer.finetune import recalibrate_batchnorm, step_modules

    data = job_data(per_class=6)
    m = model()
    m.train()
    m(*to_tensors(data, np.arange(8), m.input_size, None, None)[:2])  # move the running stats off zero
    ref = model()
    ref.load_state_dict(m.state_dict())
    n = recalibrate_batchnorm(m, data, step_modules(m, "depth"), 4, 3)
    bns = [b for b in ref.depth.modules() if isinstance(b, torch.nn.modules.batchnorm._BatchNorm)]
    assert n == len(bns) > 0
    ref.eval()
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
        bn.train()
    with torch.no_grad():
        for b in range(3):
            rgb, d, _, _ = to_tensors(data, np.arange(4 * b, 4 * b + 4), ref.input_size, None, None)
            ref(rgb, d)
    for k, v in ref.state_dict().items():
        assert torch.allclose(v.float(), m.state_dict()[k].float()), k
