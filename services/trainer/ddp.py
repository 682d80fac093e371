"""Multi-GPU / multi-process fine-tuning through torch's own launcher (torchrun + DistributedDataParallel).

    torchrun --nproc_per_node=4 -m services.trainer.ddp --bundle JOB_DIR --out OUT_DIR            # 4 GPUs (nccl)
    torchrun --nproc_per_node=2 -m services.trainer.ddp --bundle JOB_DIR --out OUT_DIR --backend gloo  # CPU

JOB_DIR is a job bundle (`job.json` + `crops.npz`, see `weaksight trainer export-job` / `core.save_bundle`).
Every rank draws the same global mini-batch of each step's `batch_size` (a pure function of seed, step and
iteration) and trains on its 1/world slice; DDP averages the gradients, so the loss is the single-process
loss (sum of weighted NLL / global batch). Rank 0 writes the resumable checkpoint and the final model;
a relaunch with the same OUT_DIR resumes. Multi-node: the usual torchrun `--nnodes/--rdzv-endpoint` flags,
with OUT_DIR on storage every node sees (only rank 0 writes, every rank reads it on resume).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel


def state_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="services.trainer.ddp", description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--backend", default="nccl" if torch.cuda.is_available() else "gloo")
    ap.add_argument("--preset", default=None, help="override the job's preset")
    ap.add_argument("--iterations-scale", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from common.model.checkpoint import save_checkpoint
    from common.model.nets import build_model
    from services.trainer.core import TrainerSettings, job_config, load_bundle
    from services.trainer.finetune import WORK_SIDE_FACTOR, CropData, Finetuner, evaluate, split_validation

    torch.set_num_threads(args.threads)
    dist.init_process_group(args.backend)
    rank, world = dist.get_rank(), dist.get_world_size()
    device = torch.device("cpu")
    if args.backend == "nccl":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(device)
    try:
        job, crops = load_bundle(args.bundle)
        cfg = job_config(
            args.preset or job.preset, TrainerSettings(iterations_scale=args.iterations_scale), args.seed
        )
        data = CropData.from_samples(job.samples, crops, job.classes, job.eta)
        train_idx, val_idx = split_validation(data, cfg)
        torch.manual_seed(args.seed)
        model = build_model(job.arch, job.classes).to(device)
        data = data.shrunk(WORK_SIDE_FACTOR * model.input_size)

        def wrap(m: torch.nn.Module) -> torch.nn.Module:
            # only requires_grad parameters are synchronised: a new wrapper per step after its freezing
            return DistributedDataParallel(m, device_ids=[device] if device.type == "cuda" else None)

        args.out.mkdir(parents=True, exist_ok=True)
        tuner = Finetuner(
            model,
            data.subset(train_idx),
            cfg,
            args.out / "finetune.pt",
            run_id=job.job_id,
            rank=rank,
            world=world,
            wrap=wrap,
        )
        res = tuner.run()
        summary = {
            "rank": rank,
            "world": world,
            "digest": state_digest(model),
            "losses": res.losses,
            "samples_seen": res.samples_seen,
            "seconds": res.seconds,
        }
        (args.out / f"rank{rank}.json").write_text(json.dumps(summary))
        if rank == 0:
            metrics = {f"val_{k}": v for k, v in evaluate(model, data.subset(val_idx)).items()}
            save_checkpoint(
                model,
                args.out / "model.pt",
                {
                    "kind": "finetune-ddp",
                    "job_id": job.job_id,
                    "world": world,
                    "metrics": metrics,
                    "rgb_init": "random",
                },
            )
        dist.barrier()
    finally:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
